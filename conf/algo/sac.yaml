# @package _global_
# SAC (Haarnoja et al. 2018) with the learned temperature of the follow-up paper; the SAC papers' defaults.
# It explores by sampling its own policy, so it selects noise=none (another noise is refused).
defaults:
  - /algo_schema_sac@algo
  - override /noise: none
  - _self_
algo:
  name: sac
  gamma: 0.99
  tau: 0.005              # soft update of the critics, every update
  batch_size: 256
  buffer_size: 1000000
  lr_actor: 3.0e-4
  lr_critic: 3.0e-4
  lr_alpha: 3.0e-4
  init_alpha: 1.0
  autotune: true          # learn alpha towards target_entropy; false keeps alpha = init_alpha
  target_entropy: null    # null: -|A|
  log_std_min: -5.0       # bounds of the policy's log-std
  log_std_max: 2.0
  critic_weight_decay: 0.0
  n_critics: 2            # clipped double Q
  utd: 1.0
  obs_norm: false
  obs_norm_clip: 10.0
  reward_scale: 1.0
  grad_clip_norm: null
  n_step: 1               # n-step returns: up to n rewards summed, bootstrap with gamma^m (1: one-step)

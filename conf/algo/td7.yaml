# @package _global_
# TD7 (Fujimoto et al. 2023): TD3 with SALE embeddings, LAP replay, value clipping and policy checkpoints, with the
# authors' settings (sfujim/TD7 c1c280d: TD7.py's Hyperparameters, main.py's arguments). It trains in bursts at
# episode ends, after its checkpoint assessment: update_schedule=episode, one env.
defaults:
  - /algo_schema_td7@algo
  - override /replay: prioritized   # LAP: the priorities each update hands back
  - _self_
learning_starts: 25000             # --timesteps_before_training 25e3
update_schedule: episode           # maybe_train_and_checkpoint at each episode's end
noise:
  sigma: 0.1                       # exploration_noise 0.1 (Gaussian, clipped to the action bounds)
algo:
  name: td7
  gamma: 0.99                      # discount
  tau: 1.0                         # the targets are copies ...
  target_every: 250                # ... every target_update_rate updates (the encoders shift then too)
  batch_size: 256
  buffer_size: 1000000
  lr_actor: 3.0e-4
  lr_critic: 3.0e-4
  lr_encoder: 3.0e-4
  critic_weight_decay: 0.0
  policy_delay: 2                  # policy_freq
  target_noise: 0.2                # target_policy_noise
  target_noise_clip: 0.5           # noise_clip
  n_critics: 2                     # the Critic's two heads, the minimum in the target
  zs_dim: 256                      # the embeddings' width
  encoder_hidden: 256              # enc_hdim, ELU
  critic_hidden: 256               # critic_hdim, ELU
  actor_hidden: 256                # actor_hdim, ReLU
  encoder_activation: elu
  critic_activation: elu
  actor_activation: relu
  lap_alpha: 0.4                   # alpha
  lap_min_priority: 1.0            # min_priority
  policy_checkpoints: true         # --use_checkpoints
  checkpoint_episodes: 1           # max_eps_before_update at first ...
  checkpoint_episodes_late: 20     # max_eps_when_checkpointing ...
  checkpoint_late_after: 750000    # steps_before_checkpointing (updates)
  checkpoint_reset_weight: 0.9     # reset_weight
  utd: 1.0                         # one update per collected step
  obs_norm: false
  obs_norm_clip: 10.0
  reward_scale: 1.0
  grad_clip_norm: null
  n_step: 1

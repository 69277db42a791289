# TD3 (Fujimoto et al. 2018) with the seed's hyper-parameter table. Explores with noise (the noise group).
defaults:
  - /algo_schema_td3@_here_
  - _self_
name: td3
gamma: 0.99
tau: 0.005
batch_size: 256
buffer_size: 1000000
lr_actor: 3.0e-4
lr_critic: 3.0e-4
critic_weight_decay: 0.0
policy_delay: 2          # actor and target updates every d-th critic update
target_noise: 0.2        # sigma~ of target policy smoothing
target_noise_clip: 0.5   # c
n_critics: 2             # clipped double Q
utd: 1.0                 # gradient updates per collected transition
obs_norm: false          # running mean/var observation normalisation
obs_norm_clip: 10.0
reward_scale: 1.0
grad_clip_norm: null     # max gradient norm; null = no clipping
n_step: 1                # n-step returns: up to n rewards summed, bootstrap with gamma^m (1: one-step)

# DDPG as a TD3 configuration: one critic, no delay, no target smoothing (target_noise_clip is then inert).
defaults:
  - td3
  - _self_
name: ddpg
policy_delay: 1
target_noise: 0.0
n_critics: 1

# Ornstein-Uhlenbeck: x += theta * (0 - x) * dt + sigma * sqrt(dt) * N(0, 1); state per env, reset per episode.
defaults:
  - /noise_schema_ou@_here_
  - _self_
sigma: 0.2
theta: 0.15
dt: 1.0
sigma_final: null
decay_steps: null

# a = clip(mu(s) + N(0, sigma), -1, 1) in the normalised action space.
defaults:
  - /noise_schema_gaussian@_here_
  - _self_
sigma: 0.1
sigma_final: null   # set with decay_steps for a linear decay of sigma
decay_steps: null

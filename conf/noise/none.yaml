# No exploration noise (the deterministic policy acts as is).
defaults:
  - /schema/noise/none@_here_
  - _self_

# No exploration noise (the deterministic policy acts as is).
defaults:
  - /noise_schema_none@_here_
  - _self_

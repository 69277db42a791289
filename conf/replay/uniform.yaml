# Every stored transition equally likely (rl_cli/replay/buffer.py ReplayBuffer; each observation stored once).
defaults:
  - /replay_schema_uniform@_here_
  - _self_

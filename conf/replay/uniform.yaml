# Every stored transition equally likely (rl_cli/replay/buffer.py ReplayBuffer; each observation stored once).
defaults:
  - /schema/replay/uniform@_here_
  - _self_

# LAP (Fujimoto et al. 2020): rows drawn in proportion to the priorities each update hands back; only for an
# algorithm that sets them (rl_cli/replay/buffer.py PrioritizedReplayBuffer).
defaults:
  - /replay_schema_prioritized@_here_
  - _self_

# @package _global_
# What `make train` runs: TD3 balancing InvertedPendulum-v5, solved (return 1000) within ~30k steps on a laptop CPU.
defaults:
  - override /env: inverted_pendulum
total_steps: 30000
learning_starts: 1000
eval:
  every: 5000
checkpoint:
  every: 10000

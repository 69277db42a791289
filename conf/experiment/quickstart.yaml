# @package _global_
# What `make train` runs: TD3 balancing InvertedPendulum-v5; seed 0 holds it at 1000 by 40k steps (minutes on a CPU).
defaults:
  - override /env: inverted_pendulum
total_steps: 40000
learning_starts: 1000
eval:
  every: 5000
checkpoint:
  every: 10000

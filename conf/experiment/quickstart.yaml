# @package _global_
# What `make train` runs: TD3 (its defaults) balancing InvertedPendulum-v5. Updates start after 256 random steps
# (one batch) instead of 25k, and 35k steps were enough for seeds 0-4 to reach the solved return (1000) here.
defaults:
  - override /env: inverted_pendulum
total_steps: 35000
learning_starts: 256
eval:
  every: 2500
checkpoint:
  every: 10000

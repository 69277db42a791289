# @package _global_
# What `make train` runs: TD3 balancing InvertedPendulum-v5, with the TD3 paper's optimiser settings (Fujimoto et
# al. 2018: Adam 1e-3 for actor and critics, batch 100) on the default 256-256 networks, and updates from step 256
# instead of 25k. On a 2-core AMD EPYC (AVX2) seeds 0-4 first reached the solved return (1000) at 15k-22.5k steps
# and held it to the end, 30k; the defaults' learning rate and batch (3e-4, 256) took 22.5k-35k steps, each step
# about twice the work.
defaults:
  - override /env: inverted_pendulum
total_steps: 30000
learning_starts: 256
algo:
  lr_actor: 1.0e-3
  lr_critic: 1.0e-3
  batch_size: 100
eval:
  every: 2500
checkpoint:
  every: 10000

# @package _global_
# DDPG as in Lillicrap et al. 2016: 400-300 networks, actor lr 1e-4, critic lr 1e-3 with L2 1e-2,
# batch 64, tau 1e-3, OU noise theta 0.15 sigma 0.2.
defaults:
  - override /algo: ddpg
  - override /noise: ou
algo:
  lr_actor: 1.0e-4
  lr_critic: 1.0e-3
  critic_weight_decay: 1.0e-2
  batch_size: 64
  tau: 1.0e-3
network:
  hidden_sizes: [400, 300]
noise:
  theta: 0.15
  sigma: 0.2

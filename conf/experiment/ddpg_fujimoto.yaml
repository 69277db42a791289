# @package _global_
# DDPG as the TD3 paper ran it ("OurDDPG", sfujim/TD3 bc98e62: OurDDPG.py, main.py): TD3's network, optimiser,
# batch and schedule without its three changes (one critic, no delay, no target smoothing).
# rl-train experiment=ddpg_fujimoto env=walker2d (--cfg job --resolve shows the values)
defaults:
  - override /algo: ddpg
  - override /noise: gaussian
# main.py's --start_timesteps, as in td3_fujimoto (run_experiments.sh lists TD3 runs only; the same main.py ran both)
learning_starts: '${by_task:${env.name},{hopper: 1000, walker2d: 1000, inverted_pendulum: 1000, inverted_double_pendulum: 1000, reacher: 1000},10000}'
update_schedule: episode         # policy.train(replay_buffer, episode_timesteps, ...) at each episode's end
algo:
  gamma: 0.99                    # discount=0.99
  tau: 0.005                     # tau=0.005, actor and critic, every iteration
  batch_size: 100                # batch_size=100
  buffer_size: 1000000           # unbounded there; 1e6 holds every step of a 1M-step run
  lr_actor: 1.0e-3               # torch.optim.Adam(self.actor.parameters())
  lr_critic: 1.0e-3              # torch.optim.Adam(self.critic.parameters()), no weight decay
  critic_weight_decay: 0.0
  policy_delay: 1                # the actor and the targets every iteration
  target_noise: 0.0              # Q target = r + discount * Q'(s', pi'(s'))
  n_critics: 1
  utd: 1.0
noise:
  sigma: 0.1                     # --expl_noise 0.1
network:
  hidden_sizes: [400, 300]       # Actor 400-300; Critic (state, action) -> 400 -> 300 -> 1
  activation: relu

# @package _global_
# TD3 as in Fujimoto et al. 2018: the authors' code at the paper's camera-ready commit (sfujim/TD3 bc98e62: main.py,
# TD3.py, run_experiments.sh). rl-train experiment=td3_fujimoto env=walker2d (--cfg job --resolve shows the values)
defaults:
  - override /algo: td3
  - override /noise: gaussian
# --start_timesteps: main.py's default is 1e4 and run_experiments.sh passes 1000 for Hopper, Walker2d, the two
# pendulums and Reacher (10000 for HalfCheetah and Ant). Humanoid, Pendulum and any other task keep main.py's 1e4:
# the script lowered it only for its small tasks. Uniform-random actions for these steps; the paper's code also
# trained during them (from its first episode's end), here updates start after them.
learning_starts: '${by_task:${env.name},{hopper: 1000, walker2d: 1000, inverted_pendulum: 1000, inverted_double_pendulum: 1000, reacher: 1000},10000}'
update_schedule: episode         # policy.train(replay_buffer, episode_timesteps, ...) at each episode's end
algo:
  gamma: 0.99                    # --discount 0.99
  tau: 0.005                     # --tau 0.005, actor and critics
  batch_size: 100                # --batch_size 100
  buffer_size: 1000000           # utils.ReplayBuffer is unbounded there; 1e6 holds every step of a 1M-step run
  lr_actor: 1.0e-3               # torch.optim.Adam(self.actor.parameters()): Adam's default lr
  lr_critic: 1.0e-3              # torch.optim.Adam(self.critic.parameters())
  critic_weight_decay: 0.0
  policy_delay: 2                # --policy_freq 2
  target_noise: 0.2              # --policy_noise 0.2
  target_noise_clip: 0.5         # --noise_clip 0.5
  n_critics: 2                   # Critic: two heads, the minimum in the target
  utd: 1.0                       # one update per collected step (episode_timesteps iterations per episode)
noise:
  sigma: 0.1                     # --expl_noise 0.1: a + N(0, 0.1), clipped to the action bounds
network:
  hidden_sizes: [400, 300]       # Actor l1 400, l2 300; Critic (state, action) -> 400 -> 300 -> 1
  activation: relu

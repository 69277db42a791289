name: pendulum
id: Pendulum-v1
kwargs: {}
num_envs: 1
max_episode_steps: null

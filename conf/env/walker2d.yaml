name: walker2d
id: Walker2d-v5
kwargs: {}
num_envs: 1
max_episode_steps: null

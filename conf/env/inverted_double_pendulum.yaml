name: inverted_double_pendulum
id: InvertedDoublePendulum-v5
kwargs: {}
num_envs: 1
max_episode_steps: null

name: inverted_pendulum
id: InvertedPendulum-v5
kwargs: {}
num_envs: 1
max_episode_steps: null

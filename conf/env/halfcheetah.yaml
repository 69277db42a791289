name: halfcheetah
id: HalfCheetah-v5
kwargs: {}
num_envs: 1
max_episode_steps: null

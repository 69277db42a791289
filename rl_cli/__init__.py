"""rl_cli: Hydra-configured DDPG and TD3 experiments on gymnasium/MuJoCo."""

__version__ = "0.1.0"

"""rl_cli: Hydra-configured DDPG, TD3 and SAC experiments on gymnasium/MuJoCo."""

from rl_cli.threads import apply_thread_defaults

__version__ = "0.1.0"

# before any rl_cli module imports torch: its OpenMP runtime reads the wait policy once, when it loads
apply_thread_defaults()

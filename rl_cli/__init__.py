"""rl_cli: Hydra-configured DDPG, TD3 and SAC experiments on gymnasium/MuJoCo."""

from rl_cli.training.threads import apply_thread_defaults

__version__ = "0.1.0"

# before any rl_cli module imports torch: its OpenMP runtime reads the wait policy once, when it loads
apply_thread_defaults()


def load_policy(path, device: str = "cpu", checkpoint: str = "last"):
    """A run directory or a .pt checkpoint -> a callable mapping numpy observations (one or a batch) to env actions.

    Imported here lazily: importing rl_cli must not load torch (the thread defaults above come first).
    """
    from rl_cli.deployment.policy import load_policy as load

    return load(path, device=device, checkpoint=checkpoint)

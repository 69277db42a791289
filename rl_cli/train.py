"""rl-train: compose the config, validate it, build the components, run the loop, return the final eval return."""

from __future__ import annotations

import math
import os
import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from rl_cli.build import build
from rl_cli.config_errors import format_config_error, is_config_error
from rl_cli.loop import train_loop
from rl_cli.paths import CONF_DIR
from rl_cli.schema import register_schemas, validate

register_schemas()


def train(cfg: DictConfig, run_dir: Path | None = None) -> float:
    """Train one run into run_dir (Hydra's output dir by default) and return its final eval return mean."""
    validate(cfg)
    run_dir = Path(run_dir) if run_dir is not None else Path(HydraConfig.get().runtime.output_dir)
    print(f"run directory: {run_dir}", flush=True)
    components, settings = build(cfg, run_dir)
    try:
        final_return = train_loop(components, settings)
    finally:
        components.close()
    print(f"TensorBoard logs: {run_dir / 'tb'}  (view: tensorboard --logdir {run_dir / 'tb'})")
    print(f"CSV logs: {run_dir / 'train.csv'}, {run_dir / 'eval.csv'}")
    print(f"checkpoints: {run_dir / 'checkpoints'}")
    print(f"final eval return: {final_return}", flush=True)
    return final_return if math.isfinite(final_return) else float("-inf")


_SHOW_FULL_ERRORS = os.environ.get("HYDRA_FULL_ERROR") == "1"


def _exit_on_config_error(exc: BaseException) -> None:
    """Config mistakes become one line on stderr and exit code 2; HYDRA_FULL_ERROR=1 keeps the traceback."""
    if _SHOW_FULL_ERRORS or not is_config_error(exc):
        raise exc
    print(f"error: {format_config_error(exc)}", file=sys.stderr)
    sys.exit(2)


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="train")
def hydra_main(cfg: DictConfig) -> float:
    try:
        return train(cfg)
    except Exception as exc:  # exits before Hydra adds its own multi-line report
        _exit_on_config_error(exc)
        raise


def cli() -> None:
    """Console entry for rl-train."""
    os.environ["HYDRA_FULL_ERROR"] = "1"  # composition errors reach us instead of Hydra's multi-line report
    try:
        hydra_main()
    except Exception as exc:
        _exit_on_config_error(exc)


if __name__ == "__main__":
    cli()

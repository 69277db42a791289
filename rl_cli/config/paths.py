"""Where things live: the YAML configs (inside the installed package, or at the repo's top level when editable), and
the run a checkpoint belongs to. Torch-free, so the commands can answer bad arguments before torch loads."""

from __future__ import annotations

from pathlib import Path

_PACKAGE_DIR = Path(__file__).resolve().parents[1]  # rl_cli/


def _find_conf_dir() -> Path:
    for candidate in (_PACKAGE_DIR / "conf", _PACKAGE_DIR.parent / "conf"):
        if (candidate / "train.yaml").is_file():
            return candidate
    raise FileNotFoundError(f"rl_cli configs not found next to {_PACKAGE_DIR} (expected conf/train.yaml)")


CONF_DIR = _find_conf_dir()


def owning_run(checkpoint: Path) -> Path | None:
    """The run directory a checkpoint belongs to: the one above its checkpoints/ folder. A file kept anywhere else
    has none, so no other directory's logs are taken for its history."""
    return checkpoint.parent.parent if checkpoint.parent.name == "checkpoints" else None

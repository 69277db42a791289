"""Where the YAML configs live: inside the installed package (wheel) or at the repo's top level (editable)."""

from __future__ import annotations

from pathlib import Path

_PACKAGE_DIR = Path(__file__).resolve().parent


def _find_conf_dir() -> Path:
    for candidate in (_PACKAGE_DIR / "conf", _PACKAGE_DIR.parent / "conf"):
        if (candidate / "train.yaml").is_file():
            return candidate
    raise FileNotFoundError(f"rl_cli configs not found next to {_PACKAGE_DIR} (expected conf/train.yaml)")


CONF_DIR = _find_conf_dir()

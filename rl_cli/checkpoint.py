"""Checkpoints: dicts of state_dicts, counters and the resolved config, written atomically, read weights-only."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import torch


def save_atomic(state: dict[str, Any], path: Path) -> None:
    """Write to a temp file in the same directory, fsync, then rename: a reader never sees a partial file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def load(path: Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load a checkpoint without unpickling arbitrary objects (weights_only=True)."""
    return torch.load(Path(path), map_location=map_location, weights_only=True)


class Checkpointer:
    """Owns checkpoints/: last.pt (periodic and final) and best.pt (new best eval return)."""

    def __init__(self, run_dir: Path):
        self.dir = Path(run_dir) / "checkpoints"

    @property
    def last_path(self) -> Path:
        return self.dir / "last.pt"

    @property
    def best_path(self) -> Path:
        return self.dir / "best.pt"

    def save_last(self, state: dict[str, Any]) -> None:
        save_atomic(state, self.last_path)

    def save_best(self, state: dict[str, Any]) -> None:
        save_atomic(state, self.best_path)

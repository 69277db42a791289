"""Checkpoints: atomic save, validated weights-only load, the last K kept, and finding what to resume from.

A checkpoint is a dict of state_dicts, counters, RNG states and the resolved config (never a pickled object).
Layout of ``checkpoints/``: ``step_<N>.pt`` (the last ``keep`` of them), ``step_<N>.buffer.pt`` beside each (the
replay buffer, unless ``checkpoint.replay_buffer=false``), ``last.pt`` (a hard link to the newest), ``best.pt``
(the best evaluation so far) and, after a divergence, ``diverged.pt``.
"""

from __future__ import annotations

import hashlib
import os
import random
import re
import sys
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rl_cli.config.paths import owning_run
from rl_cli.errors import CheckpointError, WriteError, first_line
from rl_cli.rundir.atomic import temp_beside

FORMAT = "rl_cli-checkpoint-1"
# A digest of everything else in the file, written with it and checked at every load: contents damaged in place
# (a flipped bit, overwritten floats) are refused like a file that does not load (older files carry none).
CHECKSUM_KEY = "rl_cli_checksum"
# Kept in both a checkpoint and its buffer file, so a buffer file that is not the checkpoint's own is refused.
TIE_KEY = "rl_cli_tie"
_STEP_FILE = re.compile(r"^step_(\d+)\.pt$")


def _fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _feed(digest: Any, value: Any) -> None:
    """Every tensor's dtype, shape and bytes and every other value's repr, in a fixed order, into ``digest``."""
    if isinstance(value, torch.Tensor):
        tensor = value.detach().cpu().contiguous().reshape(-1)
        if tensor.stride(-1) != 1:  # an empty or one-element view may keep a 0 stride
            tensor = torch.empty_like(tensor, memory_format=torch.contiguous_format).copy_(tensor)
        digest.update(f"T{tensor.dtype}{tuple(value.shape)}".encode())
        digest.update(memoryview(tensor.view(torch.uint8).numpy()))
    elif isinstance(value, np.ndarray):
        digest.update(f"A{value.dtype}{value.shape}".encode())
        digest.update(np.ascontiguousarray(value).tobytes())
    elif isinstance(value, dict):
        digest.update(f"D{len(value)}".encode())
        for key in sorted(value, key=repr):
            digest.update(repr(key).encode())
            _feed(digest, value[key])
    elif isinstance(value, list | tuple):
        digest.update(f"L{len(value)}".encode())
        for item in value:
            _feed(digest, item)
    else:
        digest.update(f"V{value!r}".encode())


def state_checksum(state: dict[str, Any]) -> str:
    digest = hashlib.blake2b(digest_size=16)
    _feed(digest, {key: value for key, value in state.items() if key != CHECKSUM_KEY})
    return digest.hexdigest()


def verify_checksum(state: Any, path: Path, what: str = "checkpoint") -> None:
    """A state whose checksum does not match what was written with it is damage, named with its file."""
    if isinstance(state, dict) and CHECKSUM_KEY in state and state[CHECKSUM_KEY] != state_checksum(state):
        raise CheckpointError(f"{what} {path} is damaged: its contents do not match the checksum written with it")


def save_atomic(state: dict[str, Any], path: Path) -> None:
    """Write to a temp file in the same directory, fsync, then rename: a reader never sees a partial file."""
    path = Path(path)
    state = {**state, CHECKSUM_KEY: state_checksum(state)}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_beside(path)
    try:
        with open(tmp, "wb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except (OSError, RuntimeError) as exc:  # disk full, a size limit, read-only (torch reports RuntimeError)
        Path(tmp).unlink(missing_ok=True)
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else first_line(exc, 160)
        raise WriteError(f"cannot write {path} ({reason}; disk full?): the previous checkpoint is kept "
                         "and stays valid") from exc
    except BaseException:  # a second Ctrl-C mid-write included: no partial file stays behind
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def _link_atomic(source: Path, link: Path) -> None:
    """Point ``link`` at ``source``'s data (hard link, no copy), replacing it atomically."""
    tmp = link.with_name(f".{link.name}.{os.getpid()}.tmp")
    tmp.unlink(missing_ok=True)
    os.link(source, tmp)
    os.replace(tmp, link)


def load(path: Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load without unpickling arbitrary objects: weights_only=True refuses anything that could run code."""
    return torch.load(Path(path), map_location=map_location, weights_only=True)


def _describe(exc: BaseException) -> str:
    first = first_line(exc, 160)
    if "Weights only load failed" in first or "Unsupported global" in str(exc):
        return "refused: it holds a pickled object that weights-only loading does not allow"
    return f"unreadable ({type(exc).__name__}: {first})"


# What every checkpoint holds, and the type of each part: a file with the tag but not this shape is refused.
REQUIRED = {"agent": dict, "noise": dict, "loop": dict, "warmup_rng": dict, "envs": list, "rng": dict,
            "config": dict, "counters": dict}
REQUIRED_CONFIG = ("seed", "algo", "env", "eval")


def check_structure(state: dict[str, Any], path: Path) -> None:
    """Raise CheckpointError naming the first missing or mistyped part of a tagged checkpoint."""
    for key, kind in REQUIRED.items():
        if not isinstance(state.get(key), kind):
            found = "missing" if key not in state else f"a {type(state[key]).__name__}"
            raise CheckpointError(f"checkpoint {path} is damaged: '{key}' should be a {kind.__name__}, is {found}")
    missing = [k for k in REQUIRED_CONFIG if k not in state["config"]]
    if missing:
        raise CheckpointError(f"checkpoint {path} is damaged: its config lacks {', '.join(missing)}")
    step = state["counters"].get("step")
    if not isinstance(step, int) or step < 0:
        raise CheckpointError(f"checkpoint {path} is damaged: counters.step={step!r} is not a step number")
    if state.get("has_buffer") and not isinstance(state.get("buffer_file"), str):
        raise CheckpointError(f"checkpoint {path} is damaged: it has a buffer but no buffer_file name")


def load_validated(path: Path) -> dict[str, Any]:
    """Load a checkpoint and check its format and structure; raise CheckpointError with one line otherwise."""
    try:
        state = load(path)
    except Exception as exc:
        raise CheckpointError(f"checkpoint {path} is {_describe(exc)}") from exc
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {path} is not an rl_cli checkpoint (no '{FORMAT}' format tag)")
    verify_checksum(state, path)
    check_structure(state, path)
    state.pop(CHECKSUM_KEY, None)
    return state


def rng_state() -> dict[str, Any]:
    """The global RNGs: python, numpy, torch."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    numpy_state = (kind, torch.from_numpy(keys.astype(np.int64)), pos, has_gauss, cached)
    return {"python": random.getstate(), "numpy": numpy_state, "torch": torch.get_rng_state()}


def restore_rng(state: dict[str, Any]) -> None:
    random.setstate(_as_tuple(state["python"]))
    kind, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
    torch.set_rng_state(state["torch"])


def _as_tuple(value: Any) -> Any:
    return tuple(_as_tuple(v) for v in value) if isinstance(value, list | tuple) else value


@dataclass
class Resumable:
    path: Path
    state: dict[str, Any]
    buffer: dict[str, Any] | None
    source_run: Path | None = None  # the run directory the checkpoint belongs to

    @property
    def step(self) -> int:
        return int(self.state["counters"]["step"])


def buffer_tie(run_id: str, step: int, buffer_state: dict[str, Any]) -> dict[str, Any]:
    """What ties a buffer file to its checkpoint: the writing process's random id, the step and the fill."""
    return {"run_id": run_id, "step": int(step), "size": int(buffer_state["size"]),
            "transitions": int(buffer_state.get("transitions", -1))}


def check_buffer_tie(checkpoint: Path, state: dict[str, Any], buffer_file: Path, buffer: dict[str, Any]) -> None:
    """A checkpoint written with a tie accepts only the buffer file written with it (older ones carry none)."""
    expected = state.get("buffer_tie")
    if not isinstance(expected, dict):
        return  # a checkpoint from before the tie: nothing to compare
    found = buffer.get(TIE_KEY)
    if not isinstance(found, dict):
        raise CheckpointError(f"replay buffer {buffer_file} is not the one written with {checkpoint} "
                              "(it carries no tie to it)")
    for key in ("run_id", "step", "size", "transitions"):
        if found.get(key) != expected.get(key):
            what = "another run" if key == "run_id" else f"{key} {found.get(key)}, the checkpoint's {expected.get(key)}"
            raise CheckpointError(f"replay buffer {buffer_file} is not the one written with {checkpoint} ({what})")


class Checkpointer:
    """Owns the checkpoints/ directory of one run."""

    def __init__(self, run_dir: Path, keep: int = 2, replay_buffer: bool = True):
        self.dir = Path(run_dir) / "checkpoints"
        self.keep, self.replay_buffer = keep, replay_buffer
        self.run_id = uuid.uuid4().hex  # this process's; no other run's buffer file can carry it

    @property
    def last_path(self) -> Path:
        return self.dir / "last.pt"

    @property
    def best_path(self) -> Path:
        return self.dir / "best.pt"

    @staticmethod
    def buffer_path(checkpoint: Path) -> Path:
        return checkpoint.with_name(checkpoint.stem + ".buffer.pt")

    def save(self, state: dict[str, Any], step: int, buffer_state: dict[str, Any] | None) -> Path:
        """Write step_<step>.pt (its buffer file first), point last.pt at it, drop the oldest beyond ``keep``."""
        path = self.dir / f"step_{step:010d}.pt"
        with_buffer = buffer_state is not None and self.replay_buffer
        tie = buffer_tie(self.run_id, step, buffer_state) if with_buffer else None
        try:
            if with_buffer:
                save_atomic({**buffer_state, TIE_KEY: tie}, self.buffer_path(path))
            save_atomic({**state, "format": FORMAT, "has_buffer": with_buffer, "buffer_tie": tie,
                         "buffer_file": self.buffer_path(path).name if with_buffer else None}, path)
        except BaseException:  # the older checkpoints and last.pt are untouched; drop the new half
            if not path.exists():
                self.buffer_path(path).unlink(missing_ok=True)
            raise
        _link_atomic(path, self.last_path)
        for old in self.history()[self.keep:]:
            old.unlink(missing_ok=True)
            self.buffer_path(old).unlink(missing_ok=True)
        return path

    def save_best(self, state: dict[str, Any]) -> None:
        save_atomic({**state, "format": FORMAT, "has_buffer": False}, self.best_path)

    def save_diverged(self, state: dict[str, Any]) -> Path:
        path = self.dir / "diverged.pt"
        save_atomic({**state, "format": FORMAT, "has_buffer": False}, path)
        return path

    def history(self) -> list[Path]:
        """step_<N>.pt files, newest first."""
        if not self.dir.is_dir():
            return []
        found = [(step, p) for p in self.dir.iterdir() if (step := step_of(p)) is not None]
        return [p for _, p in sorted(found, reverse=True)]

    def candidates(self) -> list[Path]:
        """step_<N>.pt newest first, then last.pt when it is not one of them (step files removed or copied)."""
        found = self.history()
        last = self.last_path
        if last.is_file() and not any(os.path.samefile(last, p) for p in found):
            found.append(last)
        return found

    def latest_valid(self) -> Resumable | None:
        """Newest checkpoint (and buffer) that loads; warns about each broken newer one. None if there are none."""
        candidates = self.candidates()
        if not candidates:
            return None
        problems = []
        for path in candidates:
            try:
                return self.open(path)
            except CheckpointError as exc:
                problems.append(str(exc))
                print(f"warning: {exc}; trying an older checkpoint", file=sys.stderr)
        raise CheckpointError(f"no valid checkpoint in {self.dir}: " + "; ".join(problems))

    def open(self, path: Path) -> Resumable:
        state = load_validated(path)
        buffer = None
        if state.get("has_buffer"):
            buffer_file = Path(path).parent / state["buffer_file"]
            try:
                buffer = load(buffer_file)
            except Exception as exc:
                raise CheckpointError(f"replay buffer {buffer_file} is {_describe(exc)}") from exc
            if not isinstance(buffer, dict) or "size" not in buffer:
                raise CheckpointError(f"replay buffer {buffer_file} is damaged: not a replay buffer state")
            verify_checksum(buffer, buffer_file, "replay buffer")
            check_buffer_tie(Path(path), state, buffer_file, buffer)
            buffer = {k: v for k, v in buffer.items() if k not in (TIE_KEY, CHECKSUM_KEY)}
        return Resumable(path, state, buffer, source_run=owning_run(Path(path)))


def step_of(path: Path) -> int | None:
    """N of a step_<N>.pt file."""
    match = _STEP_FILE.match(path.name)
    return int(match.group(1)) if match else None


def resolve_resume(resume: str | None, run_dir: Path, checkpointer: Checkpointer) -> Resumable | None:
    """resume=null: fresh; auto: newest valid checkpoint in run_dir or fresh; a run dir or a .pt file: that one.

    Only reads: nothing in run_dir is written, so a refused resume leaves the directory as it was.
    """
    if resume is None:
        return None
    if resume == "auto":
        return checkpointer.latest_valid()
    target = Path(resume).expanduser()
    if not target.exists():
        raise CheckpointError(f"resume={resume}: no such file or directory (give auto, a run directory or a .pt file)")
    if target.is_dir():
        found = Checkpointer(target, checkpointer.keep).latest_valid()
        if found is None:
            raise CheckpointError(f"resume={resume}: no checkpoints/step_*.pt in that directory")
        return found
    resumable = checkpointer.open(target)
    if target.parent.resolve() == checkpointer.dir.resolve():
        later = [p for p in checkpointer.history() if (step_of(p) or 0) > resumable.step]
        if later:  # the run went on past this checkpoint here: continuing it here would mix two histories
            raise CheckpointError(f"resume={resume} is step {resumable.step}, but this run directory already went "
                                  f"on to {later[0].name}: continuing an earlier checkpoint here would mix two "
                                  "histories (and cut the later logs); give a new hydra.run.dir to branch from it")
    return resumable

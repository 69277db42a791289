"""Temp files for writes that are renamed into place whole (checkpoints, the sweep index, exported policies,
rl-eval's results and videos)."""

from __future__ import annotations

import contextlib
import os
import re
import tempfile
from collections.abc import Iterator
from pathlib import Path

from rl_cli.errors import WriteError


def current_umask() -> int:
    """The process's umask, read without changing it (os.umask can only set it, which would race other threads)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def temp_beside(path: Path) -> Path:
    """An empty temp file in the target's directory (so the final rename is atomic), with the mode that a plain
    open() of the target would give (mkstemp's own is 0600: a checkpoint unreadable by the user's group)."""
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    os.chmod(name, 0o666 & ~current_umask())
    return Path(name)


@contextlib.contextmanager
def written_whole(path: Path) -> Iterator[Path]:
    """A temp file beside ``path`` to write, renamed onto it once the block ends; if the block fails (a full disk)
    the temp file goes and ``path`` is as it was, never a file cut short."""
    temp = temp_beside(path)
    try:
        yield temp
        os.replace(temp, path)
    except WriteError:
        raise
    except OSError as exc:  # a library writing through a file object leaves the error without a file name
        raise WriteError(f"cannot write {path}: {exc.strerror or exc}; it was left as it was") from exc
    finally:
        temp.unlink(missing_ok=True)


# .<name>.<writer pid>.partial[.mp4]: rl-train's start-up cleanup leaves a temp file alone while its writer lives
_PARTIAL = re.compile(r"^\..+\.(\d+)\.partial(\.mp4)?$")


def partial_beside(path: Path, suffix: str = "") -> Path:
    """Where to write ``path`` before renaming it into place, named with this process's pid: an rl-eval writing
    into a run's eval/ folder does not hold the run's lock, so the run's start-up must tell its file from a dead
    process's."""
    return path.with_name(f".{path.name}.{os.getpid()}.partial{suffix}")


def writer_alive(path: Path) -> bool:
    """Whether ``path`` is a ``partial_beside`` file whose writer (another process) is still running."""
    match = _PARTIAL.match(path.name)
    if match is None or int(match.group(1)) == os.getpid():
        return False
    try:
        os.kill(int(match.group(1)), 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True

"""The run directory: one run per directory, one process at a time, and logs made consistent before writing.

rl-train takes an exclusive ``flock`` on ``<run dir>/.rl_cli.lock`` before it reads or writes anything else there.
The kernel drops the lock when its process dies (even by SIGKILL), so a crash never leaves a lock that blocks the
next start; the PID kept in the file only names the owner in messages. No torch or TensorBoard here: these checks
run before the heavy imports.
"""

from __future__ import annotations

import contextlib
import csv
import errno
import fcntl
import os
import re
import shutil
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from rl_cli.errors import RunDirError, RunDirRefused
from rl_cli.rundir.atomic import writer_alive

LOCK_NAME = ".rl_cli.lock"
LOG_FILES = ("train.csv", "eval.csv")
_TEMP = re.compile(r"^\..+\.(tmp|partial)(\.mp4)?$")
_BUFFER_FILE = re.compile(r"^(step_\d+)\.buffer\.pt$")


class RunDirLock:
    """Exclusive lock on a run directory for the lifetime of one rl-train process."""

    def __init__(self, run_dir: Path):
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / LOCK_NAME
        self.fd: int | None = None

    def acquire(self) -> RunDirLock:
        make_dir(self.run_dir, "hydra.run.dir")
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise RunDirError(f"hydra.run.dir={self.run_dir}: cannot write there ({exc.strerror})") from exc
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            owner = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            os.close(fd)
            raise RunDirRefused(f"hydra.run.dir={self.run_dir} is in use by another rl-train (pid {owner}): wait for "
                              "it to end, or give another hydra.run.dir") from None
        except OSError as exc:  # a filesystem without locks (some network mounts): go on unprotected
            if exc.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS):
                raise
            print(f"warning: {self.run_dir} does not support file locks: nothing stops a second rl-train "
                  "from writing there at the same time", file=sys.stderr)
        stale = os.pread(fd, 32, 0).decode(errors="replace").strip()
        if stale and stale != str(os.getpid()):
            print(f"note: a previous rl-train (pid {stale}) ended without releasing {self.run_dir}; taking over",
                  flush=True)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self.fd = fd
        return self

    @staticmethod
    def held(run_dir: Path) -> bool:
        """True while a process (an rl-train) holds ``run_dir``'s lock; the probe takes no lock of its own: a shared
        lock is refused while the exclusive one is held, and released at once otherwise."""
        path = Path(run_dir) / LOCK_NAME
        try:
            fd = os.open(path, os.O_RDONLY)
        except FileNotFoundError:
            return False
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        finally:
            os.close(fd)  # closing drops the shared lock if the probe got it
        return False

    def release(self) -> None:
        """Clear the PID (a clean end leaves no owner to report) and drop the lock."""
        if self.fd is None:
            return
        with contextlib.suppress(OSError):
            os.ftruncate(self.fd, 0)
        os.close(self.fd)  # closing drops the flock
        self.fd = None


def make_dir(path: Path, key: str) -> None:
    """mkdir -p with one line naming the key and the reason when it cannot be made."""
    try:
        Path(path).mkdir(parents=True, exist_ok=True)
    except FileExistsError as exc:
        raise RunDirError(f"{key}={path}: a file is in the way ({exc.filename} is not a directory)") from exc
    except OSError as exc:
        raise RunDirError(f"{key}={path}: cannot create it ({exc.strerror})") from exc
    if not os.access(path, os.W_OK | os.X_OK):
        raise RunDirError(f"{key}={path}: not writable")


def _orphan_buffer(path: Path) -> bool:
    """A buffer file written for a checkpoint that never followed (a kill between the two writes): its step file
    is missing and it is newer than last.pt. One older than last.pt may still be the buffer last.pt names."""
    match = _BUFFER_FILE.match(path.name)
    if match is None or (path.parent / f"{match.group(1)}.pt").exists():
        return False
    last = path.parent / "last.pt"
    return not last.exists() or path.stat().st_mtime_ns > last.stat().st_mtime_ns


def check_can_write(path: Path, key: str) -> None:
    """The nearest existing folder above ``path`` must be a directory this process can write (or one line)."""
    parent = Path(path)
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise RunDirError(f"{key}{path}: {parent} is a file, not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise RunDirError(f"{key}{path}: {parent} is not writable")


def clean_temp_files(run_dir: Path) -> list[Path]:
    """Remove what a killed process left half-written: temp files, and buffer files whose checkpoint is missing.

    An rl-eval may be writing into eval/ without the run's lock: its temp file stays while its process lives."""
    removed = []
    for folder in (run_dir, run_dir / "checkpoints", run_dir / "eval"):
        if not folder.is_dir():
            continue
        for path in folder.iterdir():
            if path.is_file() and (_TEMP.match(path.name) or _orphan_buffer(path)) and not writer_alive(path):
                path.unlink(missing_ok=True)
                removed.append(path)
    return removed


def existing_run_files(run_dir: Path) -> list[str]:
    """What in run_dir belongs to a run that already started there (logs, TensorBoard events, checkpoints)."""
    found = [name for name in LOG_FILES if (run_dir / name).is_file() and (run_dir / name).stat().st_size > 0]
    if any((run_dir / "tb").glob("events.out.tfevents.*")):
        found.append("tb/")
    found += [f"checkpoints/{p.name}" for p in sorted((run_dir / "checkpoints").glob("*.pt"))][:3]
    return found


def start_logs_clean(run_dir: Path) -> None:
    """Remove the logs, TensorBoard events and best/diverged checkpoints of a run that starts over from step 0."""
    for name in (*LOG_FILES, "checkpoints/best.pt", "checkpoints/diverged.pt"):
        (run_dir / name).unlink(missing_ok=True)
    shutil.rmtree(run_dir / "tb", ignore_errors=True)


def copy_logs(source_run: Path, run_dir: Path) -> None:
    """Continuing another run's checkpoint in a new run dir: bring its CSV logs and TensorBoard events along."""
    for name in LOG_FILES:
        if (source_run / name).exists():
            shutil.copyfile(source_run / name, run_dir / name)
    if (source_run / "tb").is_dir():
        shutil.copytree(source_run / "tb", run_dir / "tb", dirs_exist_ok=True)


@dataclass
class CsvRepair:
    """What repair_csv did: rows after the step dropped (the resumed run writes them again), damaged rows set aside."""

    dropped: int = 0
    set_aside: list[int] = field(default_factory=list)  # line numbers, moved to <csv>.damaged
    last_step: int | None = None  # the step of the last row kept


def damaged_path(path: Path) -> Path:
    return Path(path).with_name(Path(path).name + ".damaged")


def _valid_row(line: str, fields: list[str], width: int) -> bool:
    """A complete row: a newline, the header's number of fields, a whole-number step, numbers or blanks after it."""
    if not line.endswith("\n") or len(fields) != width or not fields[0].isdigit():
        return False
    try:
        [float(value) for value in fields[1:] if value != ""]
    except ValueError:
        return False
    return True


def repair_csv(path: Path, step: int, header: Sequence[str] | None = None) -> CsvRepair:
    """Keep the header and every valid row up to ``step``, in order; set each damaged row aside.

    A damaged row (torn by a kill, garbage, or a step that does not follow the row before: a duplicate) never costs
    the valid rows after it: it is moved to ``<csv>.damaged`` and named in one line, unless its step is past
    ``step`` (then it is dropped like the valid rows there, which the resumed run writes again). Nothing is ever
    appended after a torn row. A damaged header line is replaced by ``header`` (the one the writer writes) and set
    aside too, so the rows under it stay readable.
    """
    repair = CsvRepair()
    if not path.exists():
        return repair
    lines = path.read_text(errors="replace").splitlines(keepends=True)
    if not lines:
        return repair
    expected = ",".join(header) + "\n" if header is not None else None
    if expected is not None and lines[0] != expected:
        _set_aside(path, lines, [1])
        lines[0] = expected
        repair.set_aside.append(1)
    elif not lines[0].endswith("\n"):
        header_lost = list(range(1, len(lines) + 1))
        _set_aside(path, lines, header_lost)
        path.write_text("")
        repair.set_aside = header_lost
        return repair
    width = len(next(csv.reader([lines[0]])))
    kept, damaged = [lines[0]], []
    for number, line in enumerate(lines[1:], start=2):
        fields = next(csv.reader([line]), [])
        head = fields[0].strip() if fields else ""
        if _valid_row(line, fields, width):
            if int(fields[0]) > step:
                repair.dropped += 1
                continue
            if repair.last_step is not None and int(fields[0]) <= repair.last_step:
                damaged.append(number)  # out of order: a duplicate would make the file read as two runs'
                continue
            kept.append(line)
            repair.last_step = int(fields[0])
        elif head.isdigit() and int(head) > step:
            repair.dropped += 1
        else:
            damaged.append(number)
    if damaged:
        _set_aside(path, lines, damaged)
    if len(kept) != len(lines) or repair.set_aside:
        path.write_text("".join(kept))
    repair.set_aside += damaged
    return repair


def _set_aside(path: Path, lines: list[str], numbers: list[int]) -> None:
    aside = damaged_path(path)
    with open(aside, "a") as handle:
        for number in numbers:
            handle.write(lines[number - 1] if lines[number - 1].endswith("\n") else lines[number - 1] + "\n")
    which = ", ".join(map(str, numbers[:5])) + (f" and {len(numbers) - 5} more" if len(numbers) > 5 else "")
    print(f"warning: {path}: {len(numbers)} damaged row(s) (line {which}) set aside in {aside}; every valid row "
          "is kept", file=sys.stderr, flush=True)


def cut_csv(path: Path, step: int) -> int:
    """repair_csv, returning how many lines left the file."""
    repair = repair_csv(path, step)
    return repair.dropped + len(repair.set_aside)

"""The expected failures rl-train reports as one line (no heavy imports, so config errors answer fast)."""

from __future__ import annotations


class ConfigError(ValueError):
    """A config value is out of range or inconsistent; the message is one line naming the key."""


class CheckpointError(RuntimeError):
    """No usable checkpoint: the message is one line naming the file(s)."""


class Diverged(RuntimeError):
    """A loss or parameter became non-finite; the message is one line."""


class RunDirError(RuntimeError):
    """The run directory cannot be used as asked (in use, holds another run, cannot be written); one line."""


class RunDirRefused(RunDirError):
    """The run directory is another run's (it holds one, or a live rl-train holds its lock): nothing was written
    there. A sweep job refused this way says so in the sweep's index without calling that run failed."""


class WriteError(OSError):
    """A file could not be written (disk full, a size limit, read-only); the message is one complete line."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else "write failed"


def require(ok: bool, key: str, allowed: str, value: object) -> None:
    """The one-line refusal of a config value: ``key=value is not allowed: must be <allowed>``."""
    if not ok:
        raise ConfigError(f"{key}={value!r} is not allowed: must be {allowed}")


def os_error_line(exc: OSError) -> str:
    """One line for a failed read or write: a WriteError's own (it names its file), else the file the error
    carries, where it carries one."""
    if isinstance(exc, WriteError):
        return str(exc)
    where = f" {exc.filename}" if exc.filename else ""
    return f"cannot write or read{where}: {exc.strerror or exc}"


def first_line(error: BaseException | str, limit: int = 200) -> str:
    """The first line of an error's message, for a one-line report; a longer one ends at a word with ' ...' so it
    reads as shortened rather than cut mid-word."""
    lines = str(error).strip().splitlines()
    line = lines[0].strip() if lines else (type(error).__name__ if isinstance(error, BaseException) else "")
    if len(line) <= limit:
        return line
    cut = line[:limit].rsplit(" ", 1)[0].rstrip(",;:(")
    return f"{cut} ..."

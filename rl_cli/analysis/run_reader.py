"""Reading finished or unfinished run directories back: config, overrides and eval.csv, for rl-report and indexes.

A run directory is any directory holding ``eval.csv`` beside ``.hydra/config.yaml`` (what rl-train writes); a
sweep directory is searched for them recursively.
"""

from __future__ import annotations

import csv
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import OmegaConf

from rl_cli.errors import ConfigError, first_line
from rl_cli.rundir.atomic import temp_beside

INDEX_FIELDS = ("job", "status", "last_eval_step", "total_steps", "final_return", "overrides", "dir", "error", "log")
# A sweep job that failed leaves this file in its directory: the one-line error, then the traceback.
FAILURE_FILE = "error.txt"
# A sweep job stopped by a signal leaves this file: where it stopped and its checkpoint (removed when it resumes).
STOP_FILE = "stopped.txt"
# A sweep job refused because its directory holds another run (a rerun without resume=auto) leaves this instead of
# error.txt: the run there keeps its own status in the index, beside the refusal.
REFUSED_FILE = "refused.txt"


@dataclass
class RunRecord:
    path: Path
    config: dict[str, Any]
    overrides: list[str]
    eval_steps: list[int]
    eval_returns: list[float]
    problems: list[str] = field(default_factory=list)  # rows skipped (torn) and why
    mixed: bool = False  # steps not increasing: two runs' rows in one file, not to be reported as data

    @property
    def algo(self) -> str:
        return str(self.config.get("algo", {}).get("name", "?"))

    @property
    def env_id(self) -> str:
        return str(self.config.get("env", {}).get("id", "?"))

    @property
    def seed(self) -> int | None:
        return self.config.get("seed")

    @property
    def total_steps(self) -> int | None:
        return self.config.get("total_steps")

    @property
    def last_step(self) -> int:
        return self.eval_steps[-1] if self.eval_steps else 0

    @property
    def final_return(self) -> float | None:
        return self.eval_returns[-1] if self.eval_returns else None

    @property
    def status(self) -> str:
        if not self.eval_steps:
            return "no-eval"
        if self.total_steps is not None and self.last_step < self.total_steps:
            return "unfinished"
        return "finished"


def is_run_dir(path: Path) -> bool:
    return (path / "eval.csv").is_file() and (path / ".hydra" / "config.yaml").is_file()


def _load_yaml(path: Path, kind: type, what: str) -> Any:
    """A .hydra file as a plain container of the expected kind; ConfigError naming the file otherwise."""
    try:
        value = OmegaConf.to_container(OmegaConf.load(path), resolve=False)
    except Exception as exc:
        raise ConfigError(f"{path}: cannot be read as {what} ({first_line(exc, 160)})") from exc
    if not isinstance(value, kind):
        raise ConfigError(f"{path}: should hold {what}, holds a {type(value).__name__}")
    return value


def read_config(path: Path) -> tuple[dict[str, Any], list[str]]:
    """(config, overrides) of a run or job directory; ConfigError naming a malformed file."""
    config_file = Path(path) / ".hydra" / "config.yaml"
    config = _load_yaml(config_file, dict, "a config (a mapping)") if config_file.is_file() else {}
    overrides_file = Path(path) / ".hydra" / "overrides.yaml"
    overrides = _load_yaml(overrides_file, list, "a list of overrides") if overrides_file.is_file() else []
    return config, [str(o) for o in overrides]


def read_eval_csv(eval_file: Path) -> tuple[list[int], list[float], list[str], bool]:
    """(steps, returns, problems, mixed) of an eval.csv.

    A torn last row (a kill mid-write: no newline or missing fields) is skipped with a note; a malformed row
    elsewhere is a ConfigError; steps that do not increase mark the file as mixed (two runs' rows in one file).
    """
    text = eval_file.read_text(errors="replace")
    lines = text.splitlines(keepends=True)
    rows = list(csv.reader(lines))
    if not rows or not {"step", "return_mean"} <= set(rows[0]):
        raise ConfigError(f"{eval_file}: needs the columns step and return_mean (a file rl-train wrote)")
    header = rows[0]
    step_at, return_at = header.index("step"), header.index("return_mean")
    steps: list[int] = []
    returns: list[float] = []
    problems: list[str] = []
    mixed = False
    for number, (line, row) in enumerate(zip(lines[1:], rows[1:], strict=True), start=2):
        last = number == len(lines)
        try:
            if len(row) != len(header):
                raise ValueError(f"{len(row)} fields, the header has {len(header)}")
            step, value = int(row[step_at]), float(row[return_at])
        except ValueError as exc:
            if last and (len(row) < len(header) or not line.endswith("\n")):  # cut short by a kill
                problems.append(f"{eval_file}: torn last row (line {number}) skipped")
                break
            raise ConfigError(f"{eval_file}: line {number} is not a complete row ({exc})") from exc
        if last and not line.endswith("\n"):
            problems.append(f"{eval_file}: torn last row (line {number}, no newline) skipped")
            break
        if steps and step <= steps[-1]:
            mixed = True
            problems.append(f"{eval_file}: step {step} at line {number} does not follow step {steps[-1]} "
                            "(two runs' rows in one file?)")
            break
        steps.append(step)
        returns.append(value)
    return steps, returns, problems, mixed


def read_run(path: Path) -> RunRecord:
    """Load one run directory; ConfigError naming the file when something in it cannot be read."""
    path = Path(path)
    config, overrides = read_config(path)
    if not (path / ".hydra" / "config.yaml").is_file():
        raise ConfigError(f"{path / '.hydra' / 'config.yaml'}: missing")
    steps, returns, problems, mixed = read_eval_csv(path / "eval.csv")
    return RunRecord(path, config, overrides, steps, returns, problems, mixed)


def find_runs(paths: list[Path]) -> list[RunRecord]:
    """Every run directory at or below each path, in a stable order; ConfigError for a path that holds none."""
    runs: list[RunRecord] = []
    seen: set[Path] = set()  # a run reached twice (given twice, or inside a sweep also given) counts once
    for path in map(Path, paths):
        if not path.exists():
            raise ConfigError(f"{path}: no such directory")
        if not path.is_dir():
            raise ConfigError(f"{path} is a file: give run directories, or a sweep directory that holds them")
        found = [path] if is_run_dir(path) else sorted(p.parent for p in path.rglob("eval.csv") if is_run_dir(p.parent))
        if not found:
            raise ConfigError(f"{path}: holds no run directory (eval.csv beside .hydra/config.yaml)")
        for run in found:
            if run.resolve() not in seen:
                seen.add(run.resolve())
                runs.append(read_run(run))
    return runs


def _job_number(path: Path) -> int:
    head = path.name.split("_", 1)[0]
    return int(head) if head.isdigit() else -1


def write_failure(job_dir: Path, line: str, details: str, name: str = FAILURE_FILE) -> Path:
    """error.txt (or refused.txt) in a failed job's directory: the one-line error first, then the traceback."""
    path = Path(job_dir) / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(f"{line}\n\n{details}")
    return path


def is_job_dir(path: Path) -> bool:
    """A job's directory: its config, or a record of a job that failed, was refused or never started."""
    return any((path / name).is_file() for name in (".hydra/config.yaml", FAILURE_FILE, REFUSED_FILE, STOP_FILE))


def index_row(path: Path) -> dict[str, Any]:
    """One job of a sweep as an index row; a failed or unreadable job is a row too, never a missing one."""
    row: dict[str, Any] = {"job": _job_number(path), "dir": path.name, "status": "no-eval", "last_eval_step": "",
                           "total_steps": "", "final_return": "", "overrides": "", "error": "", "log": ""}
    failure = path / FAILURE_FILE
    try:
        config, overrides = read_config(path)
        row.update(overrides=" ".join(overrides), total_steps=config.get("total_steps", ""))
        if (path / "eval.csv").is_file():
            run = read_run(path)
            final = "" if run.final_return is None else repr(run.final_return)
            row.update(status="mixed" if run.mixed else run.status, last_eval_step=run.last_step, final_return=final)
    except ConfigError as exc:
        row.update(status="unreadable", error=str(exc))
    if (path / REFUSED_FILE).is_file():  # the latest attempt was refused; the run there shows its return
        first = (path / REFUSED_FILE).read_text(errors="replace").split("\n", 1)[0]
        row.update(status="refused", error=first, log=f"{path.name}/{REFUSED_FILE}")
    elif failure.is_file():
        first = failure.read_text(errors="replace").split("\n", 1)[0]
        row.update(status="failed", error=first, log=f"{path.name}/{FAILURE_FILE}")
    elif (path / STOP_FILE).is_file():
        first = (path / STOP_FILE).read_text(errors="replace").split("\n", 1)[0]
        row.update(status="stopped", error=first, log=f"{path.name}/{STOP_FILE}")
    return row


def sweep_rows(sweep_dir: Path) -> list[dict[str, Any]]:
    sweep_dir = Path(sweep_dir)
    if not sweep_dir.is_dir():
        return []
    jobs = sorted((p for p in sweep_dir.iterdir() if p.is_dir() and is_job_dir(p)), key=_job_number)
    return [index_row(p) for p in jobs]


def write_sweep_index(sweep_dir: Path) -> Path | None:
    """index.csv at the sweep root: one row per job directory with its overrides, status and final return.

    Rewritten whole (temp file + rename) each time, so parallel jobs that finish together never mix their rows.
    """
    rows = sweep_rows(sweep_dir)
    if not rows:
        return None
    index = Path(sweep_dir) / "index.csv"
    temp = temp_beside(index)
    try:
        with open(temp, "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=INDEX_FIELDS, lineterminator="\n")
            writer.writeheader()
            writer.writerows(rows)
        os.replace(temp, index)
    finally:
        temp.unlink(missing_ok=True)
    return index

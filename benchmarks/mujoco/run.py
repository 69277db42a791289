"""MuJoCo learning benchmark, advanced run by run from a committed queue (queue.csv), beside other work.

    python benchmarks/mujoco/run.py --next --minutes 90   # start the next runs that fit in 90 minutes (detached)
    python benchmarks/mujoco/run.py --next --minutes 90 --whole --only td3-fujimoto   # whole runs of one name
    python benchmarks/mujoco/run.py --status              # the queue: recorded, running/unfinished, pending
    python benchmarks/mujoco/run.py --pause               # SIGSTOP the running jobs (while timing something else)
    python benchmarks/mujoco/run.py --unpause             # SIGCONT them
    python benchmarks/mujoco/run.py --collect             # record finished runs, rebuild report, tables, README

Each queue row is one cell (algorithm, task, seed, extra overrides): one ``rl-train`` run of 300k steps with the
algorithm's defaults, 10 deterministic eval episodes every 5k steps, one torch thread, ``resume=auto`` and a
checkpoint every 10k steps, in its own run directory ``outputs/benchmark/mujoco/<name>/<env>_seed<N>`` (so a
survived unfinished run continues where it stopped). ``--next`` skips every cell recorded under
``results/runs/``, plans the rest in queue order onto two joblib jobs, keeps those that finish within the minutes
given at the measured rate, and starts a detached driver (its pid and log are in the sweep directory); a job whose
runs end before the minutes are up takes the next pending cell that still fits in the time left. A cell longer than
the time left runs to the furthest multiple of 100k steps that fits (``total_steps`` of that segment) and continues
from its checkpoint at the next ``--next`` wherever its run directory survived: exact resume makes the segments one
run's numbers, and only a run at 300k is recorded.
``--collect`` merges: it adds or updates the records of finished local runs and never removes one, and builds the
report and tables from the recorded CSVs only, so they do not depend on which runs this machine holds.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import functools
import json
import os
import platform
import re
import signal
import statistics
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
RESULTS = HERE / "results"
RECORDS = RESULTS / "runs"
LEDGER = RESULTS / "runs.csv"
QUEUE = HERE / "queue.csv"
SWEEP = REPO / "outputs" / "benchmark" / "mujoco"
PAUSES = "pauses.csv"  # in SWEEP: one row per --pause and --unpause (event, epoch seconds)
STAMP = "%Y-%m-%d %H:%M:%S %Z"  # how run_cell writes a segment's start and end (local time)
BIN = Path(sys.executable).parent
STEPS = 300_000
# a cell longer than the time left runs to the furthest multiple of this that fits, and continues later from its
# checkpoint (resume=auto): the same numbers as one uninterrupted run
SEGMENT = 100_000
CHECKPOINT_EVERY = 10_000
LEDGER_FIELDS = ("record", "name", "algo", "env_id", "seed", "steps", "final_return", "commits", "host", "cpus",
                 "python", "started", "finished", "wall_s", "running_s", "median_sps", "command")

# The TD3 paper (Fujimoto et al. 2018): mean and sd over its 10 seeds on the v1 tasks, read from the authors' own
# learning curves (sfujim/TD3 at bc98e62, learning_curves/<task>/TD3_<task>-v1_<seed>.npy, an evaluation every 5k steps)
PAPER_TD3 = {100_000: {"HalfCheetah-v5": (5514, 584), "Hopper-v5": (659, 793), "Walker2d-v5": (770, 618),
                       "Ant-v5": (586, 195)},
             300_000: {"HalfCheetah-v5": (7697, 767), "Hopper-v5": (2410, 949), "Walker2d-v5": (3335, 1009),
                       "Ant-v5": (1953, 1069)}}
PAPER_TD3_300K = {env: mean for env, (mean, _) in PAPER_TD3[300_000].items()}
PAPER_TD3_100K = {env: mean for env, (mean, _) in PAPER_TD3[100_000].items()}
# SAC on the v4 tasks: mean and sd over 10 seeds, published by SimbaV2's authors (dojeon-ai/SimbaV2 at 14fafb2,
# results/baseline/sac.csv, the MuJoCo rows: one deterministic evaluation episode every 16,666 steps, read at the
# logged steps nearest 100k and 300k, 99,996 and 299,988). Their step grid, tasks and format are those of the CrossQ
# authors' code (Bhatt et al. 2024, adityab/CrossQ at a318a26), whose SAC baseline ran lr 1e-3 and a 5k warm-up:
# experiment=sac_bhatt.
PUBLISHED_SAC = {100_000: {"HalfCheetah-v5": (6156, 738), "Hopper-v5": (1103, 388), "Walker2d-v5": (690, 254),
                           "Ant-v5": (747, 528), "Humanoid-v5": (632, 179)},
                 300_000: {"HalfCheetah-v5": (8593, 1016), "Hopper-v5": (2160, 1034), "Walker2d-v5": (2470, 1656),
                           "Ant-v5": (3532, 1645), "Humanoid-v5": (3015, 1736)}}
PUBLISHED_SAC_300K = {env: mean for env, (mean, _) in PUBLISHED_SAC[300_000].items()}
# The seed article's "typical performance" table (section 3.2; no step budget given): DDPG, TD3, SAC
ARTICLE_TYPICAL = {"HalfCheetah-v5": (8000, 10000, 11000), "Ant-v5": (1000, 4500, 5500),
                   "Walker2d-v5": (2000, 4500, 5000), "Humanoid-v5": (500, 5000, 6000)}
ALGO_COLUMNS = ("ddpg", "td3", "sac")


@dataclass(frozen=True)
class Preset:
    """A preset's cells in the queue and the option that selects it."""

    cell: str  # the cell name of its runs (queue.csv)
    option: str  # experiment=<this>
    what: str  # whose settings, for the table's caption


@dataclass(frozen=True)
class Comparison:
    """One algorithm's like-for-like rows: its paper's figures, the cells of the presets (the one with the settings
    of the paper's figures first) and those of the defaults (the seed article's table)."""

    algo: str
    presets: tuple[Preset, ...]
    paper: str  # what the paper column holds
    figures: dict[int, dict[str, tuple[float, float | None]]]  # step -> task -> (mean, sd or None)
    note: str = ""


COMPARISONS = (
    Comparison("td3", (Preset("td3-fujimoto", "td3_fujimoto", "the paper's settings"),),
               "TD3 paper (v1 tasks, 10 seeds, mean ± sd)", PAPER_TD3),
    Comparison("sac", (Preset("sac-bhatt", "sac_bhatt", "the published runs' settings"),
                       Preset("sac-paper", "sac_haarnoja", "softlearning's, the SAC authors' code")),
               "published SAC (the CrossQ authors' SAC baseline, v4 tasks, 10 seeds, one evaluation episode per "
               "point, mean ± sd)", PUBLISHED_SAC,
               "Ant: the presets' cells use v4's observation (no contact forces), as the published runs did."),
    Comparison("ddpg", (Preset("ddpg-fujimoto", "ddpg_fujimoto", "the paper's settings"),),
               "TD3 paper's DDPG (no curve published)", {}),
)
TABLE_START, TABLE_END = "<!-- mujoco-table:start -->", "<!-- mujoco-table:end -->"


@functools.cache
def env_id(env: str) -> str:
    """The gymnasium id of a conf/env option (read once per option)."""
    text = (REPO / "conf" / "env" / f"{env}.yaml").read_text()
    return re.search(r"^id:\s*(\S+)", text, re.M).group(1)


@dataclass(frozen=True)
class Cell:
    """One queued run: ``name`` labels its record (the algorithm, or a variant such as td3-nstep3)."""

    name: str
    algo: str
    env: str
    seed: int
    overrides: tuple[str, ...]
    minutes: float  # a guess at two jobs on two cores, used until a run of the same algorithm and task is measured
    until: int = field(default=STEPS, compare=False)  # this run's last step: STEPS, or a segment's end

    @property
    def env_id(self) -> str:
        return env_id(self.env)

    @property
    def record(self) -> Path:
        return RECORDS / f"{self.name}_{self.env_id}_seed{self.seed}.csv"

    @property
    def run_dir(self) -> Path:
        return SWEEP / self.name / f"{self.env}_seed{self.seed}"

    def command(self) -> list[str]:
        return [str(BIN / "rl-train"), f"algo={self.algo}", f"env={self.env}", f"seed={self.seed}", "threads=1",
                f"total_steps={self.until}", f"checkpoint.every={CHECKPOINT_EVERY}", "resume=auto",
                "log.progress=false", f"hydra.run.dir={self.run_dir}", *self.overrides]

    def label(self) -> str:
        segment = f" (to step {self.until})" if self.until < STEPS else ""
        return f"{self.name} {self.env_id} seed {self.seed}{segment}"


class QueueError(ValueError):
    """A queue.csv row that does not read as a cell."""


def read_queue(path: Path = QUEUE) -> list[Cell]:
    cells = []
    with open(path, newline="") as handle:
        for line, row in enumerate(csv.DictReader(handle), start=2):
            try:
                if None in row:
                    raise ValueError(f"{len(row) - 1 + len(row[None])} fields")
                cells.append(Cell(row["name"], row["algo"], row["env"], int(row["seed"]),
                                  tuple(row["overrides"].split()), float(row["minutes"])))
            except (KeyError, TypeError, ValueError, AttributeError) as exc:
                raise QueueError(f"{path}:{line}: a row is name,algo,env,seed,overrides,minutes (quote overrides "
                                 f"that hold a comma): {exc}") from None
    return cells


def checkpoint_step(run_dir: Path) -> int:
    """The newest checkpoint's step in a local run dir (0 when none): where ``resume=auto`` continues."""
    steps = [int(m.group(1)) for p in (run_dir / "checkpoints").glob("step_*.pt")
             if (m := re.fullmatch(r"step_(\d+)\.pt", p.name))]
    return max(steps, default=0)


def train_rows(run_dir: Path) -> list[dict[str, str]]:
    path = run_dir / "train.csv"
    if not path.is_file():
        return []
    with open(path, newline="") as handle:
        return [row for row in csv.DictReader(handle) if row.get("time_s") and row.get("step")]


def note_pause(event: str) -> None:
    """Append a --pause ("pause") or --unpause ("unpause") with its time, so that wall times can leave it out."""
    SWEEP.mkdir(parents=True, exist_ok=True)
    with open(SWEEP / PAUSES, "a") as handle:
        handle.write(f"{event},{time.time():.0f}\n")


def pause_intervals(now: float | None = None) -> list[tuple[float, float]]:
    """(start, end) epoch seconds of every pause noted here; one not yet ended lasts until ``now``."""
    path = SWEEP / PAUSES
    events = [line.split(",") for line in path.read_text().split()] if path.is_file() else []
    intervals: list[tuple[float, float]] = []
    started: float | None = None
    for event, stamp in events:
        if event == "pause" and started is None:
            started = float(stamp)
        elif event == "unpause" and started is not None:
            intervals.append((started, float(stamp)))
            started = None
    if started is not None:
        intervals.append((started, time.time() if now is None else now))
    return intervals


def paused_seconds(start: float, end: float) -> float:
    """Seconds between ``start`` and ``end`` (epoch) that the jobs spent stopped by --pause."""
    return sum(max(0.0, min(end, b) - max(start, a)) for a, b in pause_intervals(now=end))


def epoch(stamp: str) -> float:
    return time.mktime(time.strptime(stamp, STAMP))


def segments(run_dir: Path) -> list[dict]:
    """The run's segments (one per start or resume) as ``run_cell`` noted them in benchmark.json."""
    path = run_dir / "benchmark.json"
    return json.loads(path.read_text())["segments"] if path.is_file() else []


def learning_seconds_per_step(run_dir: Path, learning_starts: int = 25_000) -> float | None:
    """Running seconds per env step after the warm-up, evaluations included and pauses (--pause) left out, over
    the run's last resume segment."""
    rows = train_rows(run_dir)
    segment: list[dict[str, str]] = []
    for row in rows:  # time_s restarts on resume: keep the rows after the last restart
        if segment and float(row["time_s"]) < float(segment[-1]["time_s"]):
            segment = []
        segment.append(row)
    segment = [r for r in segment if int(r["step"]) > learning_starts + 5000]
    if len(segment) < 5:
        return None
    first, last = segment[0], segment[-1]
    seconds = float(last["time_s"]) - float(first["time_s"])
    if noted := segments(run_dir):  # time_s counts from about when the segment started
        origin = epoch(noted[-1]["started"])
        seconds -= paused_seconds(origin + float(first["time_s"]), origin + float(last["time_s"]))
    return seconds / (int(last["step"]) - int(first["step"]))


def read_ledger() -> dict[str, dict[str, str]]:
    if not LEDGER.is_file():
        return {}
    with open(LEDGER, newline="") as handle:
        return {row["record"]: row for row in csv.DictReader(handle)}


def estimated_minutes(cell: Cell, ledger: dict[str, dict[str, str]]) -> tuple[float, str]:
    """(minutes left for the cell, where the rate came from): the cell's own run where it has started, else the
    median of the local runs of the same queue name and task, else, where that name has no record on the task
    either, the median of the local runs of the same algorithm and task under other queue names (other presets),
    else the recorded or guessed rate (``recorded_rate``), scaled by how fast this machine runs now where it has
    run cells (``speed_here``)."""
    left = max(0, cell.until - checkpoint_step(cell.run_dir))
    siblings = [d for d in sorted((SWEEP / cell.name).glob(f"{cell.env}_seed*")) if d != cell.run_dir]
    tiers = [[cell.run_dir], siblings]  # the run itself, then its queue name's other seeds
    if not any(r["name"] == cell.name and r["env_id"] == cell.env_id for r in ledger.values()):
        kin = sorted({c.name for c in read_queue() if c.algo == cell.algo and c.name != cell.name})
        tiers.append([d for name in kin for d in sorted((SWEEP / name).glob(f"{cell.env}_seed*"))])
    for tier in tiers:
        rates = {d: rate for d in tier if (rate := learning_seconds_per_step(d)) is not None}
        if rates:  # the median of the tier's runs: one slow stretch of the host does not set the estimate
            where = ", ".join(d.name if d.parent.name == cell.name else f"{d.parent.name}/{d.name}" for d in rates)
            return left * statistics.median(rates.values()) / 60, f"measured here ({where})"
    factor, measured = speed_here(ledger)
    if not measured:
        rate, source = recorded_rate(cell, ledger)
        return left * rate / 60, source
    rate, source = recorded_rate(cell, made_before_this_boot(ledger))
    return left * rate * factor / 60, f"{source}, x{factor:.2f} for this machine now ({measured} local run(s))"


def recorded_rate(cell: Cell, ledger: dict[str, dict[str, str]]) -> tuple[float, str]:
    """(running seconds per step, where it came from): the recorded runs' median (those of this CPU kind; runs on
    another kind scaled by how fast each kind ran the queue against its guesses), where the cell's queue name has
    none on its task those of the same algorithm there (another preset: a closer guess than the queue's, which
    was written before any run), else the queue's guess."""
    here = host_name()
    scale, runs = guess_scale(ledger, here)
    usable = [r for r in ledger.values() if r["env_id"] == cell.env_id and running_seconds(r) and r["steps"]]
    recorded = [r for r in usable if r["name"] == cell.name]
    kin = ""
    if not recorded:
        recorded = [r for r in usable if r.get("algo") == cell.algo]
        kin = f" of {cell.algo} under other queue names"
    same_kind = [r for r in recorded if r["host"] == here]
    if recorded:
        rows = same_kind or recorded
        # only other CPU kinds ran it: their time at this kind's speed relative to theirs, once this kind has runs
        other_scale = {host: guess_scale(ledger, host)[0] for host in {r["host"] for r in rows}}
        seconds = [running_seconds(r) / float(r["steps"]) * (scale / other_scale[r["host"]] if runs else 1.0)
                   for r in rows]
        source = f"recorded running time of {len(rows)} run(s){kin}"
        if not same_kind and runs:
            source += " on another CPU kind, scaled to this one"
        return statistics.median(seconds), source
    if runs:
        return scale * cell.minutes * 60 / STEPS, f"queue guess x{scale:.2f} ({runs} run(s) on this CPU kind)"
    return cell.minutes * 60 / STEPS, "queue guess"


def speed_here(ledger: dict[str, dict[str, str]]) -> tuple[float, int]:
    """(median over the queue's cells with a local run of its measured rate / its recorded rate, how many): the
    hosts of one CPU kind differ, and so do stretches of one host (on 2026-12-24 an AVX-512 EPYC ran the SAC
    preset about three times as fast as its kind's records said), so what this machine measures now corrects the
    estimates of the cells it has not run. Both rates, here and in the estimates it scales, come from the records
    made before this machine started (those made since are its own runs: counted twice otherwise); the measured
    rates leave out the fast warm-up, so the factor errs a little high (1.0 and 0 when there is no local run)."""
    earlier = made_before_this_boot(ledger)
    ratios = [measured / recorded_rate(cell, earlier)[0] for cell in read_queue()
              if (measured := learning_seconds_per_step(cell.run_dir)) is not None]
    return (statistics.median(ratios), len(ratios)) if ratios else (1.0, 0)


def booted_at() -> float:
    """When this machine started (the kernel's btime), or now where /proc/stat is missing."""
    with contextlib.suppress(OSError):
        for line in Path("/proc/stat").read_text().splitlines():
            if line.startswith("btime "):
                return float(line.split()[1])
    return time.time()


def made_before_this_boot(ledger: dict[str, dict[str, str]]) -> dict[str, dict[str, str]]:
    """The ledger's rows whose run started before this machine did (a row without a start time counts as one)."""
    boot = booted_at()
    earlier = {}
    for key, row in ledger.items():
        try:
            started = epoch(row["started"]) if row.get("started") else 0.0
        except ValueError:
            started = 0.0
        if started < boot:
            earlier[key] = row
    return earlier


def running_seconds(row: dict[str, str]) -> float:
    """A ledger row's running time: its wall time less the pauses, where they are known (0 when no time is)."""
    value = row.get("running_s") or row.get("wall_s")
    return float(value) if value else 0.0


def guess_scale(ledger: dict[str, dict[str, str]], host: str) -> tuple[float, int]:
    """(median of recorded running time / the queue's guess over the runs recorded on ``host``, how many): the
    guesses were made on one CPU, and another runs the whole queue faster or slower (1.0 and 0 when none)."""
    guesses = {(c.name, c.env_id, c.seed): c.minutes for c in read_queue()}
    ratios = [running_seconds(r) / 60 / guesses[key] for r in ledger.values()
              if r["host"] == host and running_seconds(r)
              and (key := (r["name"], r["env_id"], int(r["seed"]))) in guesses]
    return (statistics.median(ratios), len(ratios)) if ratios else (1.0, 0)


def fitting(cell: Cell, minutes: float, ledger: dict[str, dict[str, str]], whole_only: bool = False) -> Cell | None:
    """The cell to its last step if that fits in ``minutes``; else to the furthest SEGMENT boundary past its
    checkpoint that fits (the rest continues later, from the checkpoint); None when not even the next one does, or,
    with ``whole_only`` (a machine whose run directories may not survive), when the whole rest does not fit."""
    whole = replace(cell, until=STEPS)
    if estimated_minutes(whole, ledger)[0] <= minutes:
        return whole
    if whole_only:
        return None
    start = checkpoint_step(cell.run_dir)
    ends = range(start // SEGMENT * SEGMENT + SEGMENT, STEPS, SEGMENT)
    parts = [replace(cell, until=end) for end in ends if estimated_minutes(replace(cell, until=end), ledger)[0]
             <= minutes]
    return parts[-1] if parts else None


def plan(cells: list[Cell], minutes: float, jobs: int, ledger: dict[str, dict[str, str]],
         whole_only: bool = False) -> list[list[Cell]]:
    """Cells in queue order onto ``jobs`` slots, each to the slot free first; a cell that would not finish within
    ``minutes`` runs to the furthest segment end that does (``fitting``), or, when none does, is left for later (a
    shorter one after it may still fit); one that needs no run here (see ``to_run``) is skipped."""
    slots: list[list[Cell]] = [[] for _ in range(jobs)]
    busy = [0.0] * jobs
    for cell in cells:
        if not to_run(cell):
            continue
        slot = busy.index(min(busy))
        part = fitting(cell, minutes - busy[slot], ledger, whole_only)
        if part is not None:
            slots[slot].append(part)
            busy[slot] += estimated_minutes(part, ledger)[0]
    return [s for s in slots if s]


def pending(cells: list[Cell], only: tuple[str, ...] = ()) -> list[Cell]:
    """The cells not yet recorded; with ``only``, those of these queue names alone."""
    return [c for c in cells if not c.record.is_file() and (not only or c.name in only)]


def queue_names(text: str) -> tuple[str, ...]:
    """``--only``'s comma-separated queue names, each checked against the queue."""
    names = tuple(n for n in text.split(",") if n)
    known = sorted({c.name for c in read_queue()})
    if unknown := [n for n in names if n not in known]:
        raise QueueError(f"--only: no queue cell is named {', '.join(unknown)} (the names: {', '.join(known)})")
    return names


def to_run(cell: Cell) -> bool:
    """Whether a driver should start the cell: not while a process runs it, and not once its local run has reached
    the last step (it waits for --collect)."""
    from rl_cli.rundir.directory import RunDirLock

    return not RunDirLock.held(cell.run_dir) and checkpoint_step(cell.run_dir) < STEPS


def next_cell(cells: list[Cell], taken: set[Cell], minutes_left: float,
              ledger: dict[str, dict[str, str]], whole_only: bool = False) -> Cell | None:
    """The first cell in queue order that no job has taken, that needs a run (``to_run``) and that finishes, or
    reaches a segment's end, within ``minutes_left`` (``fitting``; as in ``plan``, one that cannot is left for
    later and a shorter one after it may go first)."""
    for cell in cells:
        if cell not in taken and to_run(cell) and (part := fitting(cell, minutes_left, ledger, whole_only)):
            return part
    return None


# ---------------------------------------------------------------- the detached driver and its control


def driver_pid() -> int | None:
    """The running driver's pid (None when none runs: no pid file, or its process is gone)."""
    path = SWEEP / "driver.pid"
    if not path.is_file():
        return None
    pid = int(path.read_text().split()[0])
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return None
    return pid if is_driver(pid) else None


def is_driver(pid: int) -> bool:
    """Whether pid is a driver (run.py --drive): a pid file outlives its driver, and the pid may be reused by an
    unrelated process, which --pause would then stop. Where /proc is missing the pid is taken at its word."""
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except FileNotFoundError:
        return not Path("/proc/self").exists()
    except OSError:
        return True
    return b"--drive" in argv and any(arg.endswith(b"run.py") for arg in argv)


def git_commit() -> str:
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True)
    dirty = subprocess.run(["git", "status", "--porcelain", "--", "rl_cli", "conf"], cwd=REPO,
                           capture_output=True, text=True).stdout.strip()
    return head.stdout.strip() + ("+dirty" if dirty else "")


def host_name() -> str:
    """The machine and its CPU kind: a run's last bits depend on it (tests/reference/README.md)."""
    from rl_cli.training.threads import cpu_kind

    return f"{platform.node()} ({cpu_kind()})"


_LOG_LOCK = threading.Lock()


def log_line(message: str) -> None:
    """One whole line of the driver's log: its jobs are threads, and ``print`` writes the text and the newline
    separately, so two jobs starting at once ran their lines together."""
    with _LOG_LOCK:
        sys.stdout.write(f"{message}\n")
        sys.stdout.flush()


def run_cell(cell: Cell) -> int:
    """Run (or continue) one cell, noting each segment's commit, host and wall time in ``benchmark.json``."""
    cell.run_dir.mkdir(parents=True, exist_ok=True)
    meta_path = cell.run_dir / "benchmark.json"
    meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {"segments": []}
    segment = {"commit": git_commit(), "host": host_name(), "cpus": os.cpu_count(),
               "python": platform.python_version(), "from_step": checkpoint_step(cell.run_dir),
               "started": time.strftime(STAMP), "command": " ".join(cell.command()[1:])}
    meta["segments"].append(segment)
    meta_path.write_text(json.dumps(meta, indent=1))
    started = time.perf_counter()
    log_line(f"start {cell.label()}: {segment['command']}")
    with open(cell.run_dir / "benchmark.log", "a") as log:
        code = subprocess.run(cell.command(), cwd=REPO, stdout=log, stderr=subprocess.STDOUT).returncode
    segment.update(ended=time.strftime(STAMP), wall_s=round(time.perf_counter() - started),
                   rc=code)
    meta_path.write_text(json.dumps(meta, indent=1))
    log_line(f"end {cell.label()}: exit {code} after {segment['wall_s']} s")
    return code


def write_plan(plan_file: Path, slots: list[list[Cell]], deadline: float, only: tuple[str, ...] = (),
               whole_only: bool = False) -> None:
    """What ``drive`` reads: each job's planned cells, the epoch time by which its further runs must end, and the
    choice of further cells (``--only``, ``--whole``)."""
    plan_file.write_text(json.dumps({"deadline": deadline, "only": list(only), "whole_only": whole_only, "slots": [
        [{**c.__dict__, "overrides": list(c.overrides)} for c in slot] for slot in slots]}))


def drive(plan_file: Path) -> None:
    """The detached driver: one joblib thread per job (each run is a subprocess, so threads suffice) that runs its
    planned cells and then, until the deadline, the next pending cell that still fits in the time left, so a job
    whose runs went faster than estimated takes another run instead of leaving its core idle."""
    from joblib import Parallel, delayed

    planned = json.loads(plan_file.read_text())
    slots = [[Cell(**{**c, "overrides": tuple(c["overrides"])}) for c in slot] for slot in planned["slots"]]
    deadline = float(planned["deadline"])
    only, whole_only = tuple(planned.get("only", ())), bool(planned.get("whole_only", False))
    taken = {cell for slot in slots for cell in slot}
    choosing = threading.Lock()
    stopping = threading.Event()

    def stop(signum: int, frame: object) -> None:
        """SIGTERM to the driver starts no other run. Sent to its group (`kill -- -<pid>`), it also stops the runs
        (each writes a checkpoint and exits); sent to the driver alone (--drain), they go on to their end. Either
        way the driver waits for them, so that run_cell notes each segment's end and wall time."""
        stopping.set()
        log_line(f"{signal.Signals(signum).name}: no other run starts; the driver waits for the running ones")

    def job(cells: list[Cell]) -> None:
        for cell in cells:
            if stopping.is_set():
                return
            run_cell(cell)
        while not stopping.is_set():
            with choosing:
                try:
                    cell = next_cell(pending(read_queue(), only), taken, (deadline - time.time()) / 60,
                                     read_ledger(), whole_only)
                except QueueError as exc:  # edited while the driver runs: the jobs running now go on
                    log_line(f"next: none, {exc}")
                    return
                if cell is None:
                    return
                taken.add(cell)
            log_line(f"next: {cell.label()} fits in the {(deadline - time.time()) / 60:.0f} min left")
            run_cell(cell)

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        Parallel(n_jobs=len(slots), backend="threading")(delayed(job)(s) for s in slots)
    finally:
        signal.signal(signal.SIGTERM, previous)
    log_line("driver done")


def start_next(minutes: float, jobs: int, only: tuple[str, ...] = (), whole_only: bool = False) -> None:
    pid = driver_pid()
    if pid is not None:
        sys.exit(f"error: a benchmark driver already runs (pid {pid}); --status shows it, --collect when it ends")
    ledger = read_ledger()
    todo = pending(read_queue(), only)
    if not todo:
        print("the queue is done: every cell is recorded" + (f" among {', '.join(only)}" if only else ""))
        return
    slots = plan(todo, minutes, jobs, ledger, whole_only)
    if not slots:
        first, source = estimated_minutes(todo[0], ledger)
        sys.exit(f"error: --minutes {minutes:g} fits no run (the next, {todo[0].label()}, needs ~{first:.0f} min, "
                 f"{source})")
    SWEEP.mkdir(parents=True, exist_ok=True)
    plan_file = SWEEP / "plan.json"
    write_plan(plan_file, slots, deadline=time.time() + minutes * 60, only=only, whole_only=whole_only)
    for number, slot in enumerate(slots):
        for cell in slot:
            needed, source = estimated_minutes(cell, ledger)
            step = checkpoint_step(cell.run_dir)
            start = f", continues from step {step}" if step else ""
            print(f"job {number}: {cell.label()} ~{needed:.0f} min ({source}){start}")
    with open(SWEEP / "driver.log", "a") as log:
        process = subprocess.Popen([sys.executable, __file__, "--drive", str(plan_file)], cwd=REPO, stdout=log,
                                   stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True)
    (SWEEP / "driver.pid").write_text(f"{process.pid}\n")
    print(f"driver pid {process.pid} (process group {process.pid}); log {SWEEP / 'driver.log'}; "
          f"--pause / --unpause stop and continue it, --collect records what finished")


def signal_driver(sig: signal.Signals, group: bool = True) -> None:
    """Send sig to the driver's process group (the driver leads it; its rl-train jobs are in it), or to the
    driver alone: SIGTERM to it alone (--drain) lets the running runs go on to their end and starts no other."""
    pid = driver_pid()
    if pid is None:
        sys.exit("error: no benchmark driver is running")
    if group:
        os.killpg(pid, sig)
        print(f"sent {sig.name} to process group {pid}")
    else:
        os.kill(pid, sig)
        print(f"sent {sig.name} to the driver (pid {pid}): the running runs go on to their end, no other starts")


# ---------------------------------------------------------------- collecting and reporting


def median_sps(run_dir: Path) -> str:
    values = [float(r["sps"]) for r in train_rows(run_dir) if r.get("sps") and int(r["step"]) > 26_000]
    return f"{statistics.median(values):.0f}" if values else ""


def ledger_row(cell: Cell, run) -> dict[str, str]:
    noted = segments(cell.run_dir)  # all of them made the run; only those that ended have a wall time
    ended = [s for s in noted if "wall_s" in s]
    walls = [s["wall_s"] for s in ended]
    paused = [paused_seconds(epoch(s["started"]), epoch(s["ended"])) for s in ended]
    first = noted[0] if noted else {}
    return {"record": cell.record.name, "name": cell.name, "algo": cell.algo, "env_id": cell.env_id,
            "seed": str(cell.seed), "steps": str(run.last_step), "final_return": f"{run.final_return:.1f}",
            "commits": " ".join(dict.fromkeys(s["commit"] for s in noted)), "host": first.get("host", ""),
            "cpus": str(first.get("cpus", "")), "python": first.get("python", ""),
            "started": first.get("started", ""), "finished": noted[-1].get("ended", "") if noted else "",
            "wall_s": str(sum(walls)) if walls else "",
            "running_s": str(round(sum(walls) - sum(paused))) if walls else "", "median_sps": median_sps(cell.run_dir),
            "command": " ".join(cell.command()[1:])}


def collect_local(cells: list[Cell]) -> list[str]:
    """Copy each finished local run's eval.csv to its record and note it in the ledger; returns what was added.

    A record is never replaced: a local run that differs from its cell's record (the cell run again, on another
    machine or commit) is named in a warning and left where it is."""
    sys.path.insert(0, str(REPO))
    from rl_cli.analysis.run_reader import is_run_dir, read_run

    ledger = read_ledger()
    added = []
    for cell in cells:
        if not is_run_dir(cell.run_dir):
            continue
        run = read_run(cell.run_dir)
        if run.status != "finished" or run.mixed or run.last_step < STEPS:  # a segment's end is not the cell's
            continue
        text = (cell.run_dir / "eval.csv").read_text()
        if cell.record.is_file() and cell.record.read_text() != text:
            print(f"warning: {cell.label()}: the finished run {cell.run_dir} differs from its record "
                  f"{cell.record.relative_to(REPO) if cell.record.is_relative_to(REPO) else cell.record}: the "
                  "record is kept (remove it by hand to record this run instead)", file=sys.stderr)
            continue
        if cell.record.is_file() and cell.record.name in ledger:
            continue
        RECORDS.mkdir(parents=True, exist_ok=True)
        cell.record.write_text(text)
        ledger[cell.record.name] = ledger_row(cell, run)
        added.append(f"{cell.label()}: {run.final_return:.0f} at step {run.last_step}")
    with open(LEDGER, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=LEDGER_FIELDS, lineterminator="\n")
        writer.writeheader()
        writer.writerows(sorted(ledger.values(), key=lambda r: r["record"]))
    return added


class RecordError(ValueError):
    """A committed record that is not a whole run: named with what is wrong, never left out of a table quietly."""


def record_problem(cell: Cell) -> str | None:
    """What keeps the cell's record from being a whole run (None when it is one, or when there is none)."""
    sys.path.insert(0, str(REPO))
    from rl_cli.analysis.run_reader import read_eval_csv
    from rl_cli.errors import ConfigError

    if not cell.record.is_file():
        return None
    try:
        steps, _, problems, mixed = read_eval_csv(cell.record)
    except (ConfigError, OSError) as exc:
        return str(exc)
    if problems or mixed:
        return problems[0]
    if not steps or steps[-1] != STEPS:
        return f"{cell.record}: ends at step {steps[-1] if steps else 'none'}, not at {STEPS}"
    return None


def recorded_runs(cells: list[Cell]) -> list:
    """The recorded CSVs as rl-report's run records (config from the queue cell each file belongs to). A record
    that is not a whole run (torn, empty, ending before 300k) is a RecordError: tables built without it would
    quietly drop a seed from a mean."""
    damaged = [problem for cell in cells if (problem := record_problem(cell)) is not None]
    if damaged:
        raise RecordError(f"{len(damaged)} record(s) not a whole run, nothing rebuilt: {'; '.join(damaged)} "
                          "(restore them from git, or remove them to run their cells again)")
    return [run_record(cell.record, cell.algo, cell.env_id, cell.seed, list(cell.overrides))
            for cell in cells if cell.record.is_file()]


def run_record(path: Path, algo: str, env_id: str, seed: int, overrides: list[str]):
    """One recorded eval.csv as rl-report's run record, named relative to results/ (report.md links it from
    there, not by this host's path)."""
    if str(REPO) not in sys.path:
        sys.path.insert(0, str(REPO))
    from rl_cli.analysis.run_reader import RunRecord, read_eval_csv

    steps, returns, problems, mixed = read_eval_csv(path)
    config = {"algo": {"name": algo}, "env": {"id": env_id}, "seed": seed, "total_steps": STEPS}
    return RunRecord(path.relative_to(RESULTS), config, overrides, steps, returns, problems, mixed)


def fmt_cell(values: list[float], low: float, high: float) -> str:
    mean = sum(values) / len(values)
    return f"{mean:.0f} [{low:.0f}, {high:.0f}] (n={len(values)})" if len(values) > 1 else f"{mean:.0f} (n=1)"


def tables(runs: list, cells: list[Cell]) -> tuple[str, str]:
    """The README's matrix (task x algorithm at 300k beside the published figures) and a per-cell detail table."""
    sys.path.insert(0, str(REPO))
    from rl_cli.commands.report import bootstrap_ci

    by_cell: dict[tuple[str, str], list] = {}
    for run in runs:
        by_cell.setdefault((run.env_id, str(run.path.name).split("_")[0]), []).append(run)
    envs = list(dict.fromkeys(c.env_id for c in cells))
    names = list(dict.fromkeys(c.name for c in cells))
    lines = ["| task | " + " | ".join(f"{n} at 300k" for n in names) + " | TD3 paper at 300k (v1, 10 seeds) "
             "| published SAC at 300k (v4, 10 seeds) | article's typical DDPG / TD3 / SAC |",
             "|---|" + "---|" * len(names) + "---|---|---|"]
    for env in envs:
        row = []
        for name in names:
            group = sorted(by_cell.get((env, name), []), key=lambda r: r.seed)
            finals = [r.final_return for r in group if r.last_step == STEPS]
            row.append(fmt_cell(finals, *bootstrap_ci(finals, 0.95, 2000)) if finals else "-")
        typical = " / ".join(f"~{v:,}" for v in ARTICLE_TYPICAL[env]) if env in ARTICLE_TYPICAL else "-"
        lines.append(f"| {env} | " + " | ".join(row) + f" | {PAPER_TD3_300K.get(env, '-')} | "
                     f"{PUBLISHED_SAC_300K.get(env, '-')} | {typical} |")
    matrix = "\n".join(lines) + "\n"
    lines = ["| task | run | seeds | mean at 100k | mean at 300k | per seed at 300k | TD3 paper at 100k |",
             "|---|---|---|---|---|---|---|"]
    for env in envs:
        for name in names:
            group = sorted(by_cell.get((env, name), []), key=lambda r: r.seed)
            if not group:
                continue
            at = [{s: v for s, v in zip(r.eval_steps, r.eval_returns, strict=True)} for r in group]
            means = []
            for step in (100_000, STEPS):
                values = [a[step] for a in at if step in a]
                means.append(f"{sum(values) / len(values):.0f}" if values else "-")
            per_seed = ", ".join(f"{r.final_return:.0f} (seed {r.seed})" for r in group)
            paper = PAPER_TD3_100K.get(env, "-") if name == "td3" else "-"
            lines.append(f"| {env} | {name} | {len(group)} | {means[0]} | {means[1]} | {per_seed} | {paper} |")
    return matrix, "\n".join(lines) + "\n"


def at_step(runs: list, step: int) -> list[float]:
    """Each run's evaluation return at ``step`` (runs without one are left out)."""
    values = []
    for run in runs:
        by_step = dict(zip(run.eval_steps, run.eval_returns, strict=True))
        if step in by_step:
            values.append(by_step[step])
    return values


def like_for_like(runs: list, cells: list[Cell]) -> str:
    """Per algorithm, one row per task: its paper's figure, its presets' cells and the defaults' cells, at 100k
    and 300k; then the IQM over tasks of returns divided by the paper's 300k figure (rl-report --normalize's
    statistic), and the seed article's "typical" figures apart, since they have no step budget."""
    sys.path.insert(0, str(REPO))
    from rl_cli.analysis import aggregate
    from rl_cli.commands.report import bootstrap_ci

    by_cell: dict[tuple[str, str], list] = {}
    for run in runs:
        by_cell.setdefault((run.env_id, str(run.path.name).split("_")[0]), []).append(run)

    def cell_text(values: list[float]) -> str:
        return fmt_cell(values, *bootstrap_ci(values, 0.95, 2000)) if values else "-"

    def paper_text(figure: tuple[float, float | None] | None) -> str:
        if figure is None:
            return "-"
        mean, sd = figure
        return f"{mean:.0f}" if sd is None else f"{mean:.0f} ± {sd:.0f}"

    envs = list(dict.fromkeys(c.env_id for c in cells))
    out = []
    for comp in COMPARISONS:
        names = (*(p.cell for p in comp.presets), comp.algo)
        tasks = [env for env in envs
                 if any(by_cell.get((env, n)) for n in names) or env in comp.figures.get(STEPS, {})]
        if not tasks:
            continue
        presets = ", ".join(f"`experiment={p.option}` ({p.what})" for p in comp.presets)
        columns = [*(p.option for p in comp.presets), "defaults"]
        out += [f"**{comp.algo.upper()}**: {comp.paper}; preset{'s' * (len(comp.presets) > 1)} {presets}; "
                "defaults: the seed article's table. rl_cli cells: mean [95% bootstrap interval] (n seeds), v5 tasks."
                + (f" {comp.note}" if comp.note else ""), "",
                "| task | paper 100k | paper 300k | " + " | ".join(f"{c} 100k | {c} 300k" for c in columns) + " |",
                "|---|---|---|" + "---|---|" * len(columns)]
        for env in tasks:
            row = [paper_text(comp.figures.get(step, {}).get(env)) for step in (100_000, STEPS)]
            for name in names:
                group = by_cell.get((env, name), [])
                row += [cell_text(at_step(group, 100_000)), cell_text([r.final_return for r in group
                                                                       if r.last_step == STEPS])]
            out.append(f"| {env} | " + " | ".join(row) + " |")
        reference = comp.figures.get(STEPS, {})
        if reference:
            scores = []
            for name in names:
                variant = {env: aggregate.normalise([r.final_return for r in by_cell.get((env, name), [])
                                                     if r.last_step == STEPS], (0.0, reference[env][0]))
                           for env in reference}
                complete = all(len(v) >= 3 for v in variant.values())
                if complete:
                    low, high = aggregate.stratified_iqm_ci(variant)
                    scores.append(f"{aggregate.pooled_iqm(variant):.2f} [{low:.2f}, {high:.2f}]")
                else:
                    ready = sum(len(v) >= 3 for v in variant.values())
                    scores.append(f"- ({ready} of {len(variant)} tasks at 3 seeds)")
            out.append(f"| IQM of return / paper's 300k ({len(reference)} tasks) | | 1.00 | "
                       + " | ".join(f"| {score}" for score in scores) + " |")
        column = ALGO_COLUMNS.index(comp.algo)
        typical = ", ".join(f"{env.split('-')[0]} ~{figures[column]:,}" for env, figures in ARTICLE_TYPICAL.items())
        out += ["", f"The seed article's \"typical\" {comp.algo.upper()} figures, with no step budget: {typical}.", ""]
    return "\n".join(out)


def provenance(ledger: dict[str, dict[str, str]]) -> str:
    """Which code made each record, and on which CPU kind (a run's last bits depend on it), from runs.csv: one row
    per commit and host, oldest first."""
    groups: dict[tuple[str, str], list[dict[str, str]]] = {}
    for row in sorted(ledger.values(), key=lambda r: (r["finished"], r["record"])):
        groups.setdefault((row["commits"], row["host"]), []).append(row)
    lines = ["| records | commit | CPU kind | finished |", "|---|---|---|---|"]
    for (commits, host), rows in groups.items():
        names = ", ".join(f"{r['name']} {r['env_id'].removesuffix('-v5')} seed {r['seed']}" for r in rows)
        kind = host.split("(", 1)[1].rstrip(")") if "(" in host else "not recorded (the Intel machine, AMX)"
        lines.append(f"| {names} | {commits} | {kind} | {rows[-1]['finished'].split(' ')[0]} |")
    return "\n".join(lines) + "\n"


def put_in_readme(path: Path, table: str) -> None:
    text = path.read_text()
    if TABLE_START in text and TABLE_END in text:
        head, rest = text.split(TABLE_START, 1)
        path.write_text(f"{head}{TABLE_START}\n{table}{TABLE_END}{rest.split(TABLE_END, 1)[1]}")


# results/ablation/: TD3 on Hopper-v5 with the TD3 paper's settings, run before the queue had presets (README's
# Findings), reported beside the defaults' Hopper records
ABLATION = RESULTS / "ablation"
HOPPER_PAPER_SETTINGS = ["algo.batch_size=100", "algo.lr_actor=1e-3", "algo.lr_critic=1e-3", "learning_starts=1000",
                         "network.hidden_sizes=[400,300]"]


def ablation_runs(runs: list) -> list:
    """TD3's Hopper records with the defaults beside the runs with the TD3 paper's settings (results/ablation/)."""
    defaults = [r for r in runs if r.config["algo"]["name"] == "td3" and r.config["env"]["id"] == "Hopper-v5"
                and not r.overrides]
    papers = [run_record(path, "td3", "Hopper-v5", int(path.stem.rsplit("seed", 1)[1]), HOPPER_PAPER_SETTINGS)
              for path in sorted(ABLATION.glob("td3_paper_settings_Hopper-v5_seed*.csv"))]
    return defaults + papers


def collect() -> None:
    cells = read_queue()
    for line in collect_local(cells):
        print(f"recorded {line}")
    runs = recorded_runs(cells)
    if not runs:
        sys.exit("error: nothing recorded yet")
    sys.path.insert(0, str(REPO))
    from rl_cli.commands.report import write_report

    write_report(runs, RESULTS)
    write_report(ablation_runs(runs), ABLATION)
    matrix, detail = tables(runs, cells)
    comparable = like_for_like(runs, cells)
    # the docs include these files (pymdownx.snippets); the README, which GitHub shows as it is, gets a copy
    (RESULTS / "table.md").write_text(f"{comparable}\n{matrix}\n{detail}")
    (RESULTS / "provenance.md").write_text(provenance(read_ledger()))
    put_in_readme(REPO / "README.md", comparable)
    print(f"{comparable}\n{matrix}\n{detail}")


def status() -> None:
    pid = driver_pid()
    print(f"driver: {'running, pid ' + str(pid) if pid else 'not running'}")
    ledger = read_ledger()
    for cell in read_queue():
        if (problem := record_problem(cell)) is not None:
            state = f"damaged record: {problem}"
        elif cell.record.is_file():
            state = "recorded"
        elif (step := checkpoint_step(cell.run_dir)) or cell.run_dir.is_dir():
            state = f"local run, checkpoint at step {step}"
        else:
            needed, source = estimated_minutes(cell, ledger)
            state = f"pending, ~{needed:.0f} min ({source})"
        print(f"{cell.label():32s} {state}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    action = parser.add_mutually_exclusive_group(required=True)
    action.add_argument("--next", action="store_true", help="start the next queued runs in the background")
    action.add_argument("--collect", action="store_true", help="record finished runs, rebuild report and tables")
    action.add_argument("--status", action="store_true")
    action.add_argument("--pause", action="store_true", help="SIGSTOP the driver and its jobs")
    action.add_argument("--unpause", action="store_true", help="SIGCONT them")
    action.add_argument("--drain", action="store_true",
                        help="let the running runs finish and start no other (the driver then ends)")
    action.add_argument("--drive", type=Path, help=argparse.SUPPRESS)  # the detached driver itself
    parser.add_argument("--minutes", type=float, default=120, help="with --next: runs must finish within this")
    parser.add_argument("--jobs", type=int, default=2, help="with --next: runs at a time (one torch thread each)")
    parser.add_argument("--only", default="", metavar="NAMES",
                        help="with --next: only the cells of these comma-separated queue names (e.g. td3-fujimoto)")
    parser.add_argument("--whole", action="store_true",
                        help="with --next: whole runs only, no segments (where run directories may not survive)")
    args = parser.parse_args()
    try:
        run_action(args)
    except (QueueError, RecordError) as exc:
        sys.exit(f"error: {exc}")


def run_action(args: argparse.Namespace) -> None:
    if args.next:
        start_next(args.minutes, args.jobs, queue_names(args.only), args.whole)
    elif args.collect:
        collect()
    elif args.status:
        status()
    elif args.pause:
        signal_driver(signal.SIGSTOP)
        note_pause("pause")
    elif args.unpause:
        signal_driver(signal.SIGCONT)
        note_pause("unpause")
    elif args.drain:
        signal_driver(signal.SIGTERM, group=False)
    else:
        drive(args.drive)


if __name__ == "__main__":
    main()

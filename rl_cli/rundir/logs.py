"""Run logs: TensorBoard scalars under tb/, train.csv and eval.csv, and console progress.

eval.csv holds only what the seed determines, so same-seed CPU runs write the same bytes; timings go to train.csv
and TensorBoard. The console shows a live bar on a terminal and plain periodic lines otherwise.
"""

from __future__ import annotations

import contextlib
import csv
import math
import re
import sys
import time
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any, TextIO

from tensorboard.compat.proto.summary_pb2 import Summary
from tqdm import tqdm

from rl_cli.config.schema import flatten
from rl_cli.rundir.directory import repair_csv
from rl_cli.rundir.trackers import TrackerSet
from rl_cli.training.video import gif_bytes


@contextlib.contextmanager
def s3_client_hidden() -> Iterator[None]:
    """tensorboard's file layer imports boto3 and botocore, where they are installed, for s3:// log directories
    (0.3-0.5 s of every start on a 2-core AMD EPYC); a run directory is local, so that import is hidden from it.
    Modules already loaded stay as they are, and a later ``import boto3`` (a tracker's) gets the real one."""
    hidden = [name for name in ("boto3", "botocore") if name not in sys.modules]
    for name in hidden:
        sys.modules[name] = None  # type: ignore[assignment]  # how Python marks a module as not importable
    try:
        yield
    finally:
        for name in hidden:
            if sys.modules.get(name, False) is None:
                del sys.modules[name]


with s3_client_hidden():
    from torch.utils.tensorboard import SummaryWriter
    from torch.utils.tensorboard.summary import hparams as hparams_summaries

# train.csv: these columns, then the agent's own metrics (Agent.METRICS, in its order), then the timings
TRAIN_HEAD = ("step", "updates", "episodes", "episode_return", "episode_length")
TRAIN_TAIL = ("threads", "sps", "time_s")
# Config sections shown as columns in TensorBoard's HParams tab
HPARAM_SECTIONS = ("algo", "noise", "replay", "network", "env", "seed", "total_steps", "learning_starts",
                   "update_schedule")
EVAL_FIELDS = ("step", "episodes", "return_mean", "return_std", "return_min", "return_max", "length_mean")

# CSV column -> TensorBoard tag (the agent adds its own metrics' tags)
TB_TAGS = {
    "episode_return": "train/episode_return", "episode_length": "train/episode_length", "sps": "perf/sps",
    "return_mean": "eval/return_mean", "return_std": "eval/return_std", "length_mean": "eval/length_mean",
}
# a tag that every train row carries (sps is always measured), and one that every eval row does: how a resumed run
# asks a tracker which rows it holds
ROW_MARKERS = (TB_TAGS["sps"], TB_TAGS["return_mean"])


def _fmt(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)
    return str(value)


def hparams_from_config(config: Mapping[str, Any]) -> dict[str, bool | int | float | str]:
    """The run's hyper-parameters as flat scalar columns (lists and nulls as text, no _target_ paths)."""
    flat = {}
    for section in HPARAM_SECTIONS:
        flat.update(flatten(section, config.get(section)))
    plain = (bool, int, float, str)
    return {key: value if isinstance(value, plain) else str(value)
            for key, value in flat.items() if not key.endswith("_target_")}


class CsvLog:
    """Append-only CSV with a fixed header; flushed after every row so a crash loses nothing written.

    A fresh run (``resume_step`` None) starts the file anew; a resumed one keeps every valid row up to its
    checkpoint's step (a damaged row is set aside beside the file, never appended to) and continues after them.
    """

    def __init__(self, path: Path, fields: tuple[str, ...], resume_step: int | None = None):
        self.fields = fields
        self.last_step: int | None = None  # of the rows kept from before the resume
        if resume_step is not None:
            self.last_step = repair_csv(path, resume_step, fields).last_step
        new = resume_step is None or not path.exists() or path.stat().st_size == 0
        self.file: TextIO = open(path, "w" if new else "a", newline="")  # noqa: SIM115 (open for the whole run)
        self.writer = csv.writer(self.file, lineterminator="\n")
        self.continued = not new
        if new:
            self.writer.writerow(fields)
            self.file.flush()

    def write(self, row: Mapping[str, Any]) -> None:
        self.writer.writerow([_fmt(row.get(name)) for name in self.fields])
        self.file.flush()

    def close(self) -> None:
        self.file.close()


class Progress:
    """tqdm bar on a terminal; otherwise a plain line about every 5% of the run."""

    def __init__(self, total: int, enabled: bool, stream: TextIO | None = None):
        self.stream = stream or sys.stdout
        self.total = total
        self.enabled = enabled
        self.bar = tqdm(total=total, unit="step", dynamic_ncols=True, file=self.stream) \
            if enabled and self.stream.isatty() else None
        self.every = max(1, total // 20)
        self.last_line = 0
        self.start = time.perf_counter()

    def update(self, step: int, sps: float | None, last_eval: float | None) -> None:
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.update(step - self.bar.n)
            post = {} if sps is None else {"sps": f"{sps:.0f}"}
            if last_eval is not None:
                post["eval"] = f"{last_eval:.1f}"
            self.bar.set_postfix(post, refresh=False)
        elif step // self.every > self.last_line // self.every or step >= self.total:
            self.last_line = step
            elapsed = time.perf_counter() - self.start
            eta = elapsed / max(step, 1) * (self.total - step)
            parts = [f"step {step}/{self.total}", f"elapsed {elapsed:.0f}s", f"eta {eta:.0f}s"]
            if sps is not None:
                parts.append(f"sps {sps:.0f}")
            if last_eval is not None:
                parts.append(f"last eval {last_eval:.2f}")
            print("  ".join(parts), file=self.stream, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


# an event file's name: events.out.tfevents.<second it was opened>.<host>.<pid>.<n>
EVENT_FILE_SECOND = re.compile(r"events\.out\.tfevents\.(\d+)\.")
# how long a writer waits for the clock to pass the newest event file's second (one second covers a resume in the
# same second as the run it continues; a clock further behind, another machine's, is not waited for)
EVENT_FILE_WAIT_S = 2.0


def wait_past_event_files(tb_dir: Path, clock: Callable[[], float] = time.time,
                          sleep: Callable[[float], None] = time.sleep) -> None:
    """Wait until the clock has passed the second in the name of every event file in ``tb_dir`` (at most
    EVENT_FILE_WAIT_S).

    TensorBoard reads a run's event files in name order and a new writer's file is named by the second it opens,
    then the host and the pid: a resume opened in the same second as the run it continues (a run killed within a
    second of its start) was read first when its pid sorted lower, so its purge of the steps after the checkpoint
    came before them and the curve went 600, 900, 300.
    """
    seconds = [int(m.group(1)) for path in tb_dir.glob("events.out.tfevents.*")
               if (m := EVENT_FILE_SECOND.match(path.name))]
    if not seconds:
        return
    newest, waited = max(seconds), 0.0
    while int(clock()) <= newest and waited < EVENT_FILE_WAIT_S:
        sleep(0.05)
        waited += 0.05


class RunLogger:
    """All of a run's logs. With ``resume_step`` it continues them: rows and events after that step are dropped.

    Nothing is touched on disk until ``open()``, which the loop calls once the checkpoint it resumes from has been
    restored: a checkpoint that does not fit is refused before any log is cut.
    """

    def __init__(self, run_dir: Path, total_steps: int, progress: bool = True, resume_step: int | None = None,
                 metrics: Mapping[str, str] | None = None, trackers: TrackerSet | None = None):
        self.run_dir = Path(run_dir)
        self.total_steps, self.show_progress, self.resume_step = total_steps, progress, resume_step
        metrics = dict(metrics or {})
        self.train_fields = (*TRAIN_HEAD, *metrics, *TRAIN_TAIL)
        self.tags = {**TB_TAGS, **metrics}
        self.last_eval: float | None = None
        self.last_sps: float | None = None
        self.trackers = trackers or TrackerSet([])  # W&B, MLflow: what TensorBoard gets, they get too
        self.finished = False
        self.opened = False
        self.trackers_started = False

    def open(self) -> RunLogger:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        purge = None if self.resume_step is None else self.resume_step + 1
        self.train_csv = CsvLog(self.run_dir / "train.csv", self.train_fields, self.resume_step)
        self.eval_csv = CsvLog(self.run_dir / "eval.csv", EVAL_FIELDS, self.resume_step)
        wait_past_event_files(self.run_dir / "tb")
        self.tb = SummaryWriter(log_dir=str(self.run_dir / "tb"), purge_step=purge)
        self.progress = Progress(self.total_steps, self.show_progress)
        self.opened = True
        self.start_trackers()
        if self.resume_step is not None:
            self._catch_up_trackers()
        return self

    def start_trackers(self) -> None:
        """Open (or, resuming, reopen) the trackers' runs; rl-train does it before it writes into the run
        directory, so a tracker that cannot start leaves nothing behind. Once only."""
        if not self.trackers_started:
            self.trackers.start(self.run_dir, resuming=self.resume_step is not None, markers=ROW_MARKERS)
            self.trackers_started = True

    def _catch_up_trackers(self) -> None:
        """Resuming: send the trackers the kept rows of train.csv and eval.csv that they lack (a crash can lose
        what a tracker had not yet written); TrackerSet skips those they hold."""
        if not self.trackers.trackers:
            return
        for log in (self.train_csv, self.eval_csv):
            log.file.flush()
            with open(log.file.name, newline="") as handle:
                for row in csv.DictReader(handle):
                    values = {key: float(text) for key, text in row.items() if key in self.tags and text}
                    self.trackers.log_scalars(self._tagged(values), int(row["step"]))

    def _tagged(self, row: Mapping[str, Any]) -> dict[str, float]:
        """A row's finite values under their TensorBoard tags (what TensorBoard and the trackers get)."""
        tagged = {}
        for key, value in row.items():
            tag = self.tags.get(key)
            if tag is not None and value is not None and math.isfinite(value):
                tagged[tag] = float(value)
        return tagged

    def _scalars(self, step: int, row: Mapping[str, Any]) -> None:
        scalars = self._tagged(row)
        for tag, value in scalars.items():
            self.tb.add_scalar(tag, value, step)
        self.trackers.log_scalars(scalars, step)

    def log_train(self, row: Mapping[str, Any]) -> None:
        unknown = set(row) - set(self.train_fields)
        if unknown:  # a metric nobody declared would be dropped silently: say so instead
            raise KeyError(f"train.csv has no column for {sorted(unknown)}: add them to the agent's METRICS")
        self.train_csv.write(row)
        self._scalars(row["step"], row)
        self.last_sps = row.get("sps")

    def log_eval(self, row: Mapping[str, Any]) -> None:
        self.eval_csv.write(row)
        self._scalars(row["step"], row)
        self.last_eval = row["return_mean"]
        self.tb.flush()

    def restore_eval(self, row: Mapping[str, Any]) -> None:
        """An eval row lost at the resumed checkpoint's own step, recomputed: into eval.csv, and to a tracker that
        lacks it (TensorBoard kept its point)."""
        self.eval_csv.write(row)
        self.trackers.log_scalars(self._tagged(row), row["step"])
        self.last_eval = row["return_mean"]

    @property
    def eval_rows_end(self) -> int | None:
        """The step of the last eval.csv row kept from before the resume (-1: none kept); None: no file continued."""
        if not self.eval_csv.continued:
            return None
        return -1 if self.eval_csv.last_step is None else self.eval_csv.last_step

    def log_video(self, tag: str, frames: list, step: int, fps: int) -> None:
        """An episode as an animated GIF in TensorBoard's Images tab."""
        height, width = frames[0].shape[:2]
        gif = gif_bytes(frames, fps)
        image = Summary.Image(height=height, width=width, colorspace=3, encoded_image_string=gif)
        self.tb._get_file_writer().add_summary(Summary(value=[Summary.Value(tag=tag, image=image)]), step)
        self.tb.flush()
        self.trackers.log_video(tag, gif, step)

    def log_hparams(self, hparams: Mapping[str, Any], metrics: Mapping[str, float], step: int) -> None:
        """The run's hyper-parameters with its final metrics, for TensorBoard's HParams tab across a sweep."""
        writer = self.tb._get_file_writer()
        for summary in hparams_summaries(dict(hparams), dict(metrics)):
            writer.add_summary(summary, step)
        for tag, value in metrics.items():
            self.tb.add_scalar(tag, value, step)
        self.tb.flush()
        self.trackers.log_summary(metrics, step)
        self.finished = True  # the loop logs these once, at the very end of a complete run

    def log_progress(self, step: int) -> None:
        self.progress.update(step, self.last_sps, self.last_eval)

    def flush(self) -> None:
        self.tb.flush()
        self.train_csv.file.flush()
        self.eval_csv.file.flush()

    def close(self) -> None:
        if not self.opened:
            self.trackers.close(self.finished)  # started, but the run stopped before its logs opened
            return
        self.opened = False
        try:
            self.progress.close()
            self.tb.close()
            self.train_csv.close()
            self.eval_csv.close()
        finally:  # a tracker run left open would take the next sweep job's logs
            self.trackers.close(self.finished)

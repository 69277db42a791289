"""Experiment trackers beside TensorBoard (which stays the local source of truth): Weights & Biases and MLflow.

The ``logger`` config group selects them (conf/logger/: tensorboard, wandb, mlflow, many). Each package is imported
only when its tracker is selected, and a missing one is one line naming the pip command, before anything runs. The
run logger (rl_cli/rundir/logs.py) forwards to every tracker what it writes to TensorBoard: the config, the train and
eval scalars, the eval video and, at the end, the final and best return; ``RunLogger.close()`` (called from
train()'s ``finally``) closes each tracker's run, so the jobs of a sweep never log into one another's runs. A
sweep's jobs share one W&B group and one MLflow experiment, named after the sweep directory.

Trackers start before the run directory is written (rl-train's start): one that cannot start (an MLflow server
that does not answer, a bad ``WANDB_MODE``) is one line and exit 2, and the fixed rerun finds the directory as it
was. A tracker that fails in the middle of a run says so in one line and is switched off; the run goes on (TensorBoard
and the CSVs have everything). A resumed run continues the tracker runs it started (their ids are kept in
``<run dir>/trackers.json``) and makes them hold every row of train.csv and eval.csv once: it asks each tracker which
steps it holds (MLflow: the run's metric history; W&B: its local run files, rl_cli/rundir/wandb_log.py), re-sends
the kept rows it lacks (a crash can lose what the tracker had not yet written, all of it for W&B killed with
SIGKILL) and skips the rows it already has (those logged between the checkpoint and the crash: an exact resume
makes them again, with the same values but for the timings).
"""

from __future__ import annotations

import contextlib
import importlib
import importlib.util
import json
import os
import sys
import tempfile
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from rl_cli.config.schema import flatten
from rl_cli.errors import ConfigError, first_line

IDS_FILE = "trackers.json"  # tracker run ids, so that a resumed run continues the same tracker runs
PACKAGES = {"wandb": "wandb", "mlflow": "mlflow"}
INSTALL = {"wandb": "pip install 'rl-cli[wandb]' (or: pip install wandb)",
           "mlflow": "pip install 'rl-cli[mlflow]' (or: pip install mlflow)"}
DEFAULT_MLFLOW_EXPERIMENT = "rl_cli"
STEP_KEY = "env_step"  # W&B's x axis for every rl_cli metric: the env step, as in TensorBoard


def require_package(backend: str) -> Any:
    """Import a tracker's package, or fail with one line naming the install command."""
    name = PACKAGES[backend]
    if importlib.util.find_spec(name) is None:
        raise ConfigError(f"logger.{backend} needs the '{name}' package, which is not installed: {INSTALL[backend]}")
    return importlib.import_module(name)


def sweep_name() -> str | None:
    """The sweep directory's name when this run is a job of a multirun (its W&B group, its MLflow experiment)."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    if HydraConfig.initialized() and HydraConfig.get().mode == RunMode.MULTIRUN:
        return Path(str(HydraConfig.get().sweep.dir)).name
    return None


def flat_config(config: Mapping[str, Any]) -> dict[str, Any]:
    """The run's config as dotted scalar keys (lists and nulls as text), for trackers that take flat params."""
    flat = flatten("", {k: v for k, v in config.items() if k != "hydra"})
    return {k: v if isinstance(v, bool | int | float | str) else str(v) for k, v in flat.items()}


def _read_ids(run_dir: Path) -> dict[str, str]:
    try:
        return dict(json.loads((run_dir / IDS_FILE).read_text()))
    except (OSError, ValueError):
        return {}


def _write_ids(run_dir: Path, ids: Mapping[str, str]) -> None:
    (run_dir / IDS_FILE).write_text(json.dumps(dict(ids), indent=1) + "\n")


class Tracker:
    """One backend. ``start`` opens (or, resuming, reopens) its run; ``close`` ends it, finished or not."""

    backend = ""

    def start(self, run_dir: Path, resuming: bool) -> str: ...
    def held_steps(self, run_dir: Path, tags: Sequence[str]) -> dict[str, set[int]]: ...
    def log_scalars(self, scalars: Mapping[str, float], step: int) -> None: ...
    def log_video(self, tag: str, gif: Path, step: int) -> None: ...
    def log_summary(self, metrics: Mapping[str, float], step: int) -> None: ...
    def close(self, finished: bool) -> None: ...


class WandbTracker(Tracker):
    backend = "wandb"

    def __init__(self, settings: Mapping[str, Any], config: Mapping[str, Any]):
        self.wandb = require_package("wandb")
        self.settings, self.config = dict(settings), dict(config)
        self.run: Any = None

    def start(self, run_dir: Path, resuming: bool) -> str:
        wandb, s = self.wandb, self.settings
        run_id = _read_ids(run_dir).get(self.backend) if resuming else None
        self.run = wandb.init(
            project=s.get("project"), entity=s.get("entity"), group=s.get("group") or sweep_name(),
            name=s.get("name") or run_dir.name, tags=list(s.get("tags") or []), mode=s.get("mode"),
            dir=str(run_dir), config={k: v for k, v in self.config.items() if k != "hydra"},
            id=run_id, resume="allow" if run_id else None, reinit="create_new",
            settings=wandb.Settings(console="off", quiet=True, silent=True, save_code=False, disable_git=True))
        self.run.define_metric(STEP_KEY)
        self.run.define_metric("*", step_metric=STEP_KEY)
        return str(self.run.id)

    def held_steps(self, run_dir: Path, tags: Sequence[str]) -> dict[str, set[int]]:
        from rl_cli.rundir import wandb_log

        held: dict[str, set[int]] = {tag: set() for tag in tags}
        for path in wandb_log.run_files(run_dir, str(self.run.id)):
            for row in wandb_log.history(path):
                if STEP_KEY in row:
                    for tag in tags:
                        if tag in row:
                            held[tag].add(int(row[STEP_KEY]))
        return held

    def log_scalars(self, scalars: Mapping[str, float], step: int) -> None:
        self.run.log({**scalars, STEP_KEY: step})

    def log_video(self, tag: str, gif: Path, step: int) -> None:
        self.run.log({tag: self.wandb.Video(str(gif), format="gif"), STEP_KEY: step})

    def log_summary(self, metrics: Mapping[str, float], step: int) -> None:
        self.run.summary.update({**metrics, STEP_KEY: step})

    def close(self, finished: bool) -> None:
        if self.run is not None:
            run, self.run = self.run, None
            run.finish(exit_code=0 if finished else 1)


class MlflowTracker(Tracker):
    """Through MLflow's own client (no global active run, so the jobs of a sweep in one process stay apart)."""

    backend = "mlflow"
    BATCH = 100  # MLflow takes at most this many params or metrics per log_batch call

    def __init__(self, settings: Mapping[str, Any], config: Mapping[str, Any]):
        require_package("mlflow")
        from mlflow.entities import Metric, Param
        from mlflow.exceptions import MlflowException
        from mlflow.tracking import MlflowClient

        self.Metric, self.Param, self.MlflowException = Metric, Param, MlflowException
        self.settings, self.config = dict(settings), dict(config)
        uri = self.settings.get("tracking_uri")
        # tracking_uri: null means MLflow's own MLFLOW_TRACKING_URI, which counts as the user's choice all the same
        self.where = "logger.mlflow.tracking_uri" if uri is not None else "MLFLOW_TRACKING_URI"
        uri = uri if uri is not None else os.environ.get("MLFLOW_TRACKING_URI")
        if uri is not None and str(uri).startswith("file:"):
            # MLflow 3 refuses a file store unless told: here the user named one
            os.environ.setdefault("MLFLOW_ALLOW_FILE_STORE", "true")
        try:
            self.client = MlflowClient(tracking_uri=uri)
        except MlflowException as exc:
            first = first_line(exc)
            raise ConfigError(f"{self.where}={uri!r} cannot be used: {first}") from exc
        self.uri = uri
        self.run_id: str | None = None

    def _experiment_id(self, name: str) -> str:
        found = self.client.get_experiment_by_name(name)
        if found is not None:
            return str(found.experiment_id)
        try:
            return str(self.client.create_experiment(name))
        except self.MlflowException:  # a parallel job of the same sweep made it first
            return str(self.client.get_experiment_by_name(name).experiment_id)

    def start(self, run_dir: Path, resuming: bool) -> str:
        with quick_requests():  # a server that does not answer is one line in seconds, not minutes of retries
            try:
                return self._start(run_dir, resuming)
            except self.MlflowException as exc:
                raise ConfigError(f"{self.where}={self.uri!r}: could not start a run ({first_line(exc)})") from exc

    def _start(self, run_dir: Path, resuming: bool) -> str:
        s = self.settings
        run_id = _read_ids(run_dir).get(self.backend) if resuming else None
        if run_id is not None:
            self.client.update_run(run_id, status="RUNNING")
            self.run_id = run_id
            return run_id
        experiment = s.get("experiment") or sweep_name() or DEFAULT_MLFLOW_EXPERIMENT
        run = self.client.create_run(self._experiment_id(experiment), run_name=s.get("run_name") or run_dir.name,
                                     tags={"rl_cli.run_dir": str(run_dir.resolve())})
        self.run_id = run.info.run_id
        params = [self.Param(k, str(v)[:6000]) for k, v in flat_config(self.config).items()]
        for i in range(0, len(params), self.BATCH):
            self.client.log_batch(self.run_id, params=params[i:i + self.BATCH])
        self.client.log_dict(self.run_id, {k: v for k, v in self.config.items() if k != "hydra"}, "config.yaml")
        return self.run_id

    def held_steps(self, run_dir: Path, tags: Sequence[str]) -> dict[str, set[int]]:
        with quick_requests():
            return {tag: {m.step for m in self.client.get_metric_history(self.run_id, tag)} for tag in tags}

    def _metrics(self, values: Mapping[str, float], step: int) -> None:
        now = int(time.time() * 1000)
        metrics = [self.Metric(k, float(v), now, step) for k, v in values.items()]
        for i in range(0, len(metrics), self.BATCH):
            self.client.log_batch(self.run_id, metrics=metrics[i:i + self.BATCH])

    def log_scalars(self, scalars: Mapping[str, float], step: int) -> None:
        self._metrics(scalars, step)

    def log_video(self, tag: str, gif: Path, step: int) -> None:
        self.client.log_artifact(self.run_id, str(gif), artifact_path=tag)

    def log_summary(self, metrics: Mapping[str, float], step: int) -> None:
        self._metrics(metrics, step)

    def close(self, finished: bool) -> None:
        if self.run_id is not None:
            run_id, self.run_id = self.run_id, None
            self.client.set_terminated(run_id, status="FINISHED" if finished else "FAILED")


# MLflow's HTTP client retries a request 7 times with backoff (over four minutes for a server that is not there);
# while a run starts its tracker, one try with a short timeout, unless the user set these variables
QUICK_MLFLOW_REQUESTS = {"MLFLOW_HTTP_REQUEST_MAX_RETRIES": "0", "MLFLOW_HTTP_REQUEST_TIMEOUT": "10"}


@contextlib.contextmanager
def quick_requests() -> Iterator[None]:
    """QUICK_MLFLOW_REQUESTS for the duration (the user's own values win), then the environment as it was."""
    added = {k: v for k, v in QUICK_MLFLOW_REQUESTS.items() if k not in os.environ}
    os.environ.update(added)
    try:
        yield
    finally:
        for key in added:
            os.environ.pop(key, None)


TRACKERS: dict[str, type[Tracker]] = {"wandb": WandbTracker, "mlflow": MlflowTracker}


def make_trackers(logger_cfg: Mapping[str, Any] | None, config: Mapping[str, Any]) -> list[Tracker]:
    """The trackers the ``logger`` config selects besides TensorBoard; imports their packages now, so a missing
    one fails before anything is written."""
    selected = {k: v for k, v in dict(logger_cfg or {}).items() if v is not None and k in TRACKERS}
    return [TRACKERS[name](settings, config) for name, settings in selected.items()]


class TrackerSet:
    """The run's trackers as one: a call that fails switches that tracker off with one line, never the run."""

    def __init__(self, trackers: list[Tracker]):
        self.trackers = list(trackers)
        self.media: Path | None = None  # a temp folder for the GIFs handed to the trackers
        # resuming: per backend, the steps at which its run already holds each marker tag (a row with a marker at
        # a held step is not sent to it again)
        self.held: dict[str, dict[str, set[int]]] = {}

    def _each(self, what: str, call: Any, only: Any = None) -> None:
        for tracker in list(self.trackers):
            if only is not None and not only(tracker):
                continue
            try:
                call(tracker)
            except Exception as exc:
                self.trackers.remove(tracker)
                first = first_line(exc)
                print(f"warning: logger.{tracker.backend} failed to {what} ({type(exc).__name__}: {first}): it is "
                      "off for the rest of this run (TensorBoard and the CSVs have everything)", file=sys.stderr)
                self._close_one(tracker, finished=False)

    def start(self, run_dir: Path, resuming: bool, markers: Sequence[str] = ()) -> None:
        """Open each tracker's run; resuming, also learn which steps it holds of each ``markers`` tag (one tag
        that every row of a kind carries: a train row, an eval row)."""
        ids = _read_ids(run_dir) if resuming else {}
        for tracker in self.trackers:
            try:
                ids[tracker.backend] = tracker.start(run_dir, resuming)
            except ConfigError:
                raise
            except Exception as exc:
                first = first_line(exc)
                raise ConfigError(f"logger.{tracker.backend}: could not start a run ({type(exc).__name__}: "
                                  f"{first})") from exc
        if self.trackers:
            _write_ids(run_dir, ids)
        if resuming and markers:
            self._each("read back what it holds",
                       lambda t: self.held.__setitem__(t.backend, t.held_steps(run_dir, markers)))

    def _lacks(self, tracker: Tracker, scalars: Mapping[str, float], step: int) -> bool:
        held = self.held.get(tracker.backend, {})
        return not any(step in held[tag] for tag in scalars if tag in held)

    def log_scalars(self, scalars: Mapping[str, float], step: int) -> None:
        """To every tracker that does not hold this row yet (see ``start``)."""
        if scalars:
            self._each("log scalars", lambda t: t.log_scalars(scalars, step),
                       only=lambda t: self._lacks(t, scalars, step))

    def log_video(self, tag: str, gif_bytes: bytes, step: int) -> None:
        if not self.trackers:
            return
        self.media = self.media or Path(tempfile.mkdtemp(prefix="rl_cli_media_"))
        path = self.media / f"{tag.replace('/', '_')}_step{step}.gif"
        path.write_bytes(gif_bytes)
        self._each("log the video", lambda t: t.log_video(tag, path, step))

    def log_summary(self, metrics: Mapping[str, float], step: int) -> None:
        self._each("log the final metrics", lambda t: t.log_summary(metrics, step))

    @staticmethod
    def _close_one(tracker: Tracker, finished: bool) -> None:
        try:
            tracker.close(finished)
        except Exception as exc:
            print(f"warning: logger.{tracker.backend} could not close its run ({type(exc).__name__}: {exc})",
                  file=sys.stderr)

    def close(self, finished: bool) -> None:
        trackers, self.trackers = self.trackers, []
        for tracker in trackers:
            self._close_one(tracker, finished)
        if self.media is not None:
            import shutil

            shutil.rmtree(self.media, ignore_errors=True)
            self.media = None

"""rl-train: compose the config, validate it, build the components, run the loop, return the final eval return.

A run's start reads one way, each step in one place: validate the config (before torch loads: fast answers), lock
the run directory, resolve what to run (``resolve_start``: the resume source and its compatibility, every refusal),
build the components (``training/build.py``, in memory), load their state (``training/loop.py`` ``start_state``: a
checkpoint that does not fit is refused here), take the run directory (``_take_run_dir``: its config and logs are
written only now), run the loop.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import sys
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig, OmegaConf

from rl_cli.analysis.run_reader import FAILURE_FILE, REFUSED_FILE, STOP_FILE, write_failure
from rl_cli.config.messages import format_config_error, is_config_error, yaml_error_line
from rl_cli.config.paths import CONF_DIR
from rl_cli.config.schema import (
    check_resume_compatible,
    register_schemas,
    upgrade_composed,
    upgrade_saved_config,
    validate,
)
from rl_cli.errors import CheckpointError, Diverged, RunDirError, RunDirRefused, WriteError, os_error_line
from rl_cli.rundir.directory import (
    LOCK_NAME,
    RunDirLock,
    clean_temp_files,
    copy_logs,
    existing_run_files,
    start_logs_clean,
)
from rl_cli.sweeps import index as callbacks
from rl_cli.sweeps.launchers import threads_for_job
from rl_cli.sweeps.stop_sweep import JobGuard
from rl_cli.training import graceful_stop as signals
from rl_cli.training.graceful_stop import GracefulStop, InterruptedAfterWrite, StopRequested, SweepStopped

if TYPE_CHECKING:
    from rl_cli.rundir.checkpoint import Resumable

register_schemas()

# Whether the user asked for tracebacks. rl-train itself sets HYDRA_FULL_ERROR=1 (so errors reach it instead of
# Hydra's multi-line report); the user's own choice travels to sweep jobs in RL_CLI_FULL_ERROR.
FULL_ERROR_VAR = "RL_CLI_FULL_ERROR"


def _show_tracebacks() -> bool:
    return os.environ.get(FULL_ERROR_VAR, os.environ.get("HYDRA_FULL_ERROR", "0")) == "1"


def train(cfg: DictConfig, run_dir: Path | None = None) -> float:
    """Train one run into run_dir (Hydra's output dir by default) and return its final eval return mean."""
    cfg = upgrade_composed(cfg)  # an older run's saved config (--config-path) names its parts as they were
    validate(cfg)  # before torch, gymnasium and TensorBoard load: a bad value answers fast
    _stop_if_signalled()
    run_dir = Path(run_dir) if run_dir is not None else Path(HydraConfig.get().runtime.output_dir)
    print(f"run directory: {run_dir}", flush=True)
    lock = RunDirLock(run_dir).acquire()
    try:
        return _train_locked(cfg, run_dir)
    finally:
        lock.release()


@dataclass
class RunStart:
    """What a run starts from, decided before anything is built or written."""

    resumable: Resumable | None  # the checkpoint it continues, None for a fresh start
    existing: list[str]  # the run files already in its directory
    other_source: bool  # the checkpoint is another run's, or kept outside any run's checkpoints/ folder


def _train_locked(cfg: DictConfig, run_dir: Path) -> float:
    """A run's start, step by step: what to run, the components, their state, the run directory, the loop."""
    from rl_cli.training.build import build
    from rl_cli.training.loop import start_state, train_loop

    start = resolve_start(cfg, run_dir)
    # in memory only: an env, kwargs or buffer size that fails here leaves the run directory as it was
    components, settings = build(cfg, run_dir, None if start.resumable is None else start.resumable.step)
    try:
        state = start_state(components, settings, start.resumable)  # a checkpoint that does not fit: refused here
        components.logger.start_trackers()  # one that cannot start is refused here too, with nothing written
        _stop_if_signalled()  # a signal during start-up: stop before the first write
    except BaseException:
        components.close()
        raise
    _take_run_dir(cfg, run_dir, start)
    stop = GracefulStop().install()
    try:
        final_return = train_loop(components, settings, state, stop)
    finally:
        stop.uninstall()
        components.close()
    print(f"TensorBoard logs: {run_dir / 'tb'}  (view: tensorboard --logdir {run_dir / 'tb'})")
    print(f"CSV logs: {run_dir / 'train.csv'}, {run_dir / 'eval.csv'}")
    print(f"checkpoints: {run_dir / 'checkpoints'}")
    print(f"final eval return: {final_return}", flush=True)
    return final_return if math.isfinite(final_return) else float("-inf")


def resolve_start(cfg: DictConfig, run_dir: Path) -> RunStart:
    """The checkpoint to continue (resume=), checked against this config and this run directory, and the thread
    count a sweep job may use; every refusal of a start happens here, before anything is built."""
    from rl_cli.rundir.checkpoint import resolve_resume
    from rl_cli.training.build import build_checkpointer

    clean_temp_files(run_dir)
    resumable = resolve_resume(cfg.resume, run_dir, build_checkpointer(cfg, run_dir))
    existing = existing_run_files(run_dir)
    other_source = resumable is not None and (resumable.source_run is None
                                              or resumable.source_run.resolve() != run_dir.resolve())
    if resumable is not None:
        check_resume_compatible(upgrade_saved_config(resumable.state["config"]),
                                OmegaConf.to_container(cfg, resolve=True, enum_to_str=True))
        if other_source and existing:
            raise RunDirRefused(f"hydra.run.dir={run_dir} already holds a run ({', '.join(existing)}): continue "
                                f"{resumable.source_run or resumable.path} into a new hydra.run.dir, or pass "
                                "resume=auto to continue the run that is there")
    elif existing and cfg.resume != "auto":
        raise RunDirRefused(f"hydra.run.dir={run_dir} already holds a run ({', '.join(existing)}): pass resume=auto "
                            "to continue it, or give another hydra.run.dir")
    if cfg.threads is None:
        threads, why = threads_for_job(_sweep_launcher())
        if threads is not None:
            cfg.threads = threads
            print(f"torch threads: {threads} ({why})", flush=True)
    return RunStart(resumable, existing, other_source)


def _take_run_dir(cfg: DictConfig, run_dir: Path, start: RunStart) -> None:
    """Every check has passed: from here on the run directory is this run's to write (its config, its logs)."""
    resumable = start.resumable
    _save_hydra_files(cfg, run_dir)
    for record in (FAILURE_FILE, REFUSED_FILE, STOP_FILE):  # an earlier attempt's, in a sweep job's directory
        (run_dir / record).unlink(missing_ok=True)
    if resumable is None and start.existing:
        print(f"resume=auto: no checkpoint in {run_dir / 'checkpoints'}: starting from step 0, and its old logs "
              f"({', '.join(start.existing)}) start clean", flush=True)
        start_logs_clean(run_dir)
    if resumable is not None:
        if start.other_source and resumable.source_run is not None:
            copy_logs(resumable.source_run, run_dir)
        elif start.other_source:
            print(f"{resumable.path} is not in a run's checkpoints/ folder, so no logs come with it: this run's "
                  f"logs start at step {resumable.step}", flush=True)
        print(f"resuming from {resumable.path} at step {resumable.step}", flush=True)
        if resumable.buffer is None:
            print("warning: that checkpoint holds no replay buffer: the resumed run starts with an empty one "
                  "and is not the run that would have happened", file=sys.stderr)
    if not cfg.checkpoint.replay_buffer:
        print("warning: checkpoint.replay_buffer=false: a resume from these checkpoints will be inexact",
              file=sys.stderr)
    if cfg.total_steps <= cfg.learning_starts:
        print(f"warning: total_steps={cfg.total_steps} <= learning_starts={cfg.learning_starts}: no update happens; "
              "the final eval return is that of the untrained policy", file=sys.stderr)


def _stop_if_signalled() -> None:
    """A SIGTERM or Ctrl-C that came before the loop began: stop with nothing written."""
    signum = signals.first_signal()
    if signum is not None:
        raise StopRequested(signum, None, None)


def _save_hydra_files(cfg: DictConfig, run_dir: Path) -> None:
    """.hydra/config.yaml, hydra.yaml and overrides.yaml, written by rl-train (hydra.output_subdir is null) only
    once the run directory is known to be this run's, so a refused start never replaces another run's record."""
    if not HydraConfig.initialized():
        return
    hydra_cfg = HydraConfig.instance().cfg
    folder = run_dir / ".hydra"
    folder.mkdir(parents=True, exist_ok=True)
    for name, node in (("config.yaml", cfg), ("hydra.yaml", hydra_cfg),
                       ("overrides.yaml", hydra_cfg.hydra.overrides.task)):
        partial = folder / f".{name}.tmp"
        OmegaConf.save(node, partial)
        os.replace(partial, folder / name)


def _sweep_launcher() -> DictConfig | None:
    """The launcher node when this job is part of a multirun (it decides how many cores the job may use)."""
    if _in_multirun():
        return HydraConfig.get().launcher
    return None


def _in_multirun() -> bool:
    return HydraConfig.initialized() and HydraConfig.get().mode == RunMode.MULTIRUN


def _unwritable_run_dir(exc: BaseException) -> str | None:
    """Hydra's log file cannot be opened (a read-only run dir, a read-only mount): the line naming the directory."""
    cause = exc.__cause__
    if isinstance(exc, ValueError) and "Unable to configure handler" in str(exc) and isinstance(cause, OSError):
        where = Path(cause.filename).parent if cause.filename else "the run directory"
        key = "hydra.sweep.dir" if _in_multirun() else "hydra.run.dir"
        return f"error: {key}={where}: cannot write there ({cause.strerror or cause})"
    return None


# Set once Hydra has made the run directory and called the task: an OSError before that is the directory's own
_task_started = False


def _run_dir_not_made(exc: BaseException) -> str | None:
    """Hydra could not create the run directory (under a regular file, on a read-only mount, a name too long): like
    any run-directory problem, exit 2 with the line naming it."""
    if _task_started or not isinstance(exc, OSError) or exc.filename is None:
        return None
    key = "hydra.sweep.dir" if _in_multirun() or {"-m", "--multirun"} & set(sys.argv[1:]) else "hydra.run.dir"
    return f"error: {key}={exc.filename}: cannot create it ({exc.strerror or exc})"


def _os_error_line(exc: OSError) -> str:
    return os_error_line(exc)


def failure(exc: BaseException) -> tuple[int, str]:
    """(exit code, one line) for any failure.

    0 done, 1 unexpected or system failure (and a sweep with failed jobs), 2 bad config, checkpoint or run dir,
    3 training diverged, 128 + signal stopped by a signal after a checkpoint.
    """
    if isinstance(exc, StopRequested):
        return 128 + exc.signum, str(exc)
    if isinstance(exc, InterruptedAfterWrite):
        return 130, ("stopped by a second Ctrl-C, which came during a checkpoint write and waited for it to be "
                     "complete; the checkpoints written are complete (resume=auto)")
    if isinstance(exc, KeyboardInterrupt):
        return 130, "stopped by a second Ctrl-C; the checkpoints already written are complete (resume=auto)"
    if isinstance(exc, Diverged):
        return 3, f"error: {exc}"
    if isinstance(exc, CheckpointError | RunDirError) or is_config_error(exc):
        return 2, f"error: {format_config_error(exc)}"
    if (line := yaml_error_line(exc)) is not None:
        return 2, line
    if (line := _run_dir_not_made(exc)) is not None:
        return 2, line
    if isinstance(exc, WriteError):
        return 1, f"error: {exc}"
    if isinstance(exc, OSError):
        return 1, f"error: {_os_error_line(exc)}"
    if isinstance(exc, MemoryError):
        return 1, "error: out of memory (a smaller algo.buffer_size or algo.batch_size needs less)"
    if (line := _unwritable_run_dir(exc)) is not None:
        return 2, line
    if isinstance(exc, ValueError) and str(exc).startswith("Only one of --run, --multirun, --cfg"):  # Hydra's own
        return 2, (f"error: {exc}: -m sweeps, --cfg prints one config; to see a sweep job's config, give its values "
                   "without -m (rl-train seed=1 --cfg job)")
    if isinstance(exc, ValueError) and "No trials are completed yet" in str(exc):  # Optuna's study.best_trial
        return 1, ("error: no trial of the Optuna study completed (each one failed: see the jobs above), so it has "
                   "no best trial and wrote no optimization_results.yaml")
    text = str(exc).strip().splitlines()
    return 1, (f"error: unexpected {type(exc).__name__}: {text[0] if text else ''} "
               "(HYDRA_FULL_ERROR=1 shows the traceback)")


class FailedJob:
    """What a failed sweep job returns instead of raising, so the sweep goes on. It is no number: Optuna's
    sweeper then records the trial as failed (max_failure_rate lets the study continue)."""

    def __init__(self, line: str):
        self.line = line

    def __float__(self) -> float:
        raise ValueError(self.line)

    def __str__(self) -> str:
        return f"job failed ({self.line})"


class StoppedJob(FailedJob):
    """What a sweep job stopped by a signal returns (its checkpoint written, or nothing when it never began)."""

    def __str__(self) -> str:
        return f"job stopped ({self.line})"


def _record_job_stop(exc: StopRequested) -> StoppedJob:
    """stopped.txt in the job's directory (the index shows where it stopped) and one line naming the job."""
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    if exc.checkpoint is not None:
        with contextlib.suppress(OSError):
            (run_dir / STOP_FILE).write_text(f"{exc}\n")
    print(f"{exc} [job {HydraConfig.get().job.num}]", file=sys.stderr, flush=True)
    return StoppedJob(str(exc))


def _record_job_not_started(signum: int) -> StoppedJob:
    """A job the launcher handed over after the sweep was stopped: Hydra has made its directory (and train.log);
    stopped.txt there says it never began, so the index has its row and resume=auto runs it from the start."""
    line = f"not started: the sweep was stopped by {signal.Signals(signum).name}; nothing was run"
    with contextlib.suppress(OSError):
        (Path(HydraConfig.get().runtime.output_dir) / STOP_FILE).write_text(f"{line}\n")
    return StoppedJob(line)


def _record_job_failure(cfg: DictConfig, exc: BaseException) -> FailedJob:
    """A failed sweep job: one line on stderr, error.txt in its directory for the index, and a FailedJob for the
    sweeper, so the other jobs still run."""
    _, line = failure(exc)
    if _show_tracebacks():
        traceback.print_exception(exc, file=sys.stderr)
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    refused = isinstance(exc, RunDirRefused)  # the directory is another run's: its record stays as it is
    where = ""
    try:
        if not refused and not (run_dir / ".hydra" / "config.yaml").exists():
            _save_hydra_files(cfg, run_dir)  # so the index can show the job's overrides
        path = write_failure(run_dir, line, "".join(traceback.format_exception(exc)),
                             REFUSED_FILE if refused else FAILURE_FILE)
        where = f" (details: {path})"
    except OSError:
        pass
    print(f"{line} [job {HydraConfig.get().job.num}]{where}", file=sys.stderr, flush=True)
    return FailedJob(line)


def _exit_for(exc: BaseException) -> None:
    """One line on stderr (the traceback first when asked for) and the failure's exit code."""
    code, line = failure(exc)
    if _show_tracebacks():
        traceback.print_exception(exc, file=sys.stderr)
    print(line, file=sys.stderr, flush=True)
    sys.exit(code)


def _remove_unused_run_dir() -> None:
    """A single run refused before it wrote anything (a bad value, a missing checkpoint) leaves no directory in
    outputs/runs/: Hydra made its default timestamped directory, which then holds only Hydra's empty log and the
    lock file. A directory the user named (hydra.run.dir=) stays, as does anything holding more."""
    hydra_cfg = HydraConfig.get()
    if any(o.split("=", 1)[0].lstrip("+~") == "hydra.run.dir" for o in hydra_cfg.overrides.hydra):
        return
    run_dir = Path(hydra_cfg.runtime.output_dir)
    log = run_dir / f"{hydra_cfg.job.name}.log"
    with contextlib.suppress(OSError):
        names = {p.name for p in run_dir.iterdir()}
        unused = names <= {log.name, LOCK_NAME} and not (log.exists() and log.stat().st_size)
        if unused and not RunDirLock.held(run_dir):
            for name in names:
                (run_dir / name).unlink()
            run_dir.rmdir()


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="train")
def hydra_main(cfg: DictConfig) -> float | FailedJob:
    global _task_started
    _task_started = True
    if not _in_multirun():
        try:
            return train(cfg)
        except BaseException as exc:  # exit here, before Hydra adds its own "Error executing job" report
            if isinstance(exc, SystemExit):
                raise
            _remove_unused_run_dir()
            _exit_for(exc)
    # a signal stops the whole sweep: this job checkpoints, no other starts (SystemExit: submitit's requeue)
    with JobGuard(Path(str(HydraConfig.get().sweep.dir))) as job:
        before = job.stopped_before_start()
        if before is not None:
            return _record_job_not_started(before)
        try:
            return train(cfg)
        except StopRequested as exc:
            stopped = _record_job_stop(exc)
            if job.in_parent:
                raise SweepStopped(exc.signum) from None  # the basic launcher: dispatch nothing more
            if job.orphaned:  # the sweep's parent died: nobody reads a result
                sys.stderr.flush()
                os._exit(128 + exc.signum)
            return stopped
        except Exception as exc:
            return _record_job_failure(cfg, exc)


def cli() -> None:
    """Console entry for rl-train."""
    os.environ.setdefault(FULL_ERROR_VAR, "1" if os.environ.get("HYDRA_FULL_ERROR") == "1" else "0")
    os.environ["HYDRA_FULL_ERROR"] = "1"  # composition errors reach us instead of Hydra's multi-line report
    signals.reset()
    stop = GracefulStop().install()  # from the first moment: a signal only sets a flag
    try:
        try:
            hydra_main()
        except SystemExit:
            raise
        except SweepStopped:
            pass
        except BaseException as exc:
            if signals.first_signal() is None or not callbacks.sweep_running():
                summary = callbacks.failed_sweep_summary()  # the sweeper failed after its jobs: list them first
                if summary is not None:
                    print(summary.text(), flush=True)
                _exit_for(exc)
            # a stopped sweep whose launcher then failed (a job killed after the grace period): sum it up below
        summary = callbacks.take_sweep_summary() or callbacks.stopped_sweep_summary()
        if summary is not None:
            print(summary.text(), flush=True)
            if summary.signum is not None:
                sys.exit(128 + summary.signum)
            if summary.failed:
                sys.exit(1)
    finally:
        callbacks.close_sweep_watcher()
        stop.uninstall()


if __name__ == "__main__":
    cli()

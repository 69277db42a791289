"""Shared fixtures: compose configs the way rl-train does, and run the real CLI in a subprocess."""

from __future__ import annotations

import contextlib
import functools
import io
import os
import subprocess
import sys
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

# Two xdist workers run beside each other (and beside whatever else the machine runs), some cases at 2-3 torch
# threads: OpenMP threads that spin would then starve each other (one 2-thread case here took 466 s for 100
# steps beside a benchmark job). A sleeping wait policy changes only the speed, never a number
# (rl_cli/training/threads.py); set before torch loads, inherited by the CLI subprocesses; a wait policy of your
# own wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import DictConfig

from rl_cli.config.paths import CONF_DIR
from rl_cli.config.schema import register_schemas

REPO = Path(__file__).resolve().parents[1]
RL_TRAIN = Path(sys.executable).parent / "rl-train"

@functools.cache
def algo_options() -> list[str]:
    """Every conf/algo option whose algorithm is registered (rl_cli/algorithms/): the tests that promise something
    of every algorithm (thread invariance, resume, export, portability, learning) take their list from here."""
    from rl_cli.algorithms import algorithms

    options = sorted(p.stem for p in (CONF_DIR / "algo").glob("*.yaml"))
    return [name for name in options if compose_cfg([f"algo={name}"]).algo.agent in algorithms()]


def narrow(algo: str, width: int) -> list[str]:
    """Overrides that make ``algo``'s networks ``width`` wide, for cases whose finding does not depend on the width:
    the width keys its spec declares where it builds its own networks (TD7), else the network group's."""
    from rl_cli.algorithms import algorithm

    own = algorithm(compose_cfg([f"algo={algo}"]).algo.agent).width_keys
    return [f"algo.{key}={width}" for key in own] if own else [f"network.hidden_sizes=[{width},{width}]"]


# A few hundred steps on Pendulum: enough to exercise warm-up, updates, eval, logs and checkpoints.
TINY = ["env=pendulum", "total_steps=400", "learning_starts=200", "algo.batch_size=64", "eval.every=200",
        "eval.episodes=2", "log.every=100", "checkpoint.every=200", "log.progress=false", "threads=1"]


def compose_cfg(overrides: Sequence[str] = ()) -> DictConfig:
    register_schemas()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose(config_name="train", overrides=list(overrides))


def run_cli(args: Sequence[str], cwd: Path, env: dict[str, str] | None = None,
            exe: Path = RL_TRAIN, timeout: float = 600) -> subprocess.CompletedProcess:
    base = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    full_env = {**base, **(env or {})}
    return subprocess.run([str(exe), *args], cwd=cwd, env=full_env, capture_output=True, text=True,
                          timeout=timeout)


@dataclass
class CliResult:
    returncode: int
    stdout: str
    stderr: str


@contextlib.contextmanager
def cli_warnings():
    """Warnings as the installed command shows them: Python's default filters, printed on (redirected) stderr.
    Under pytest they would be recorded instead, so a warning a user sees beside an error line went unnoticed."""
    with warnings.catch_warnings():
        warnings.resetwarnings()
        for category in (DeprecationWarning, PendingDeprecationWarning, ImportWarning, ResourceWarning):
            warnings.simplefilter("ignore", category)
        warnings.showwarning = lambda message, category, filename, lineno, file=None, line=None: sys.stderr.write(
            warnings.formatwarning(message, category, filename, lineno, line))
        yield


def run_in_process(entry: Callable[[], None], prog: str, args: Sequence[str]) -> CliResult:
    """A console entry point (rl_cli.commands.train.cli, ...) run in this process with argv set: the same code path
    as the installed command, without a new interpreter and torch import per case. The environment is restored after."""
    saved_argv, saved_env = sys.argv, dict(os.environ)
    os.environ.pop("HYDRA_FULL_ERROR", None)
    os.environ.pop("RL_CLI_FULL_ERROR", None)
    out, err = io.StringIO(), io.StringIO()
    code = 0
    sys.argv = [prog, *args]
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), cli_warnings():
            try:
                entry()
            except SystemExit as exc:
                code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    finally:
        sys.argv = saved_argv
        os.environ.clear()
        os.environ.update(saved_env)
    return CliResult(code, out.getvalue(), err.getvalue())


@pytest.fixture(autouse=True)
def restore_torch_threads():
    """build() applies cfg.threads process-wide; keep one test's setting from leaking into the next."""
    import torch

    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


@pytest.fixture(autouse=True)
def forget_signals():
    """rl_cli.training.graceful_stop remembers the first SIGTERM/SIGINT of its process (a sweep's later jobs must
    not start): a test that sends one must not stop the in-process runs of the tests after it."""
    from rl_cli.training import graceful_stop as signals

    signals.reset()
    yield
    signals.reset()


def train_cli(*args: str) -> CliResult:
    """rl-train's console entry, in this process."""
    from rl_cli.commands.train import cli

    return run_in_process(cli, "rl-train", args)


def eval_cli(*args: str) -> CliResult:
    """rl-eval's console entry, in this process."""
    from rl_cli.commands.evaluate import cli

    return run_in_process(lambda: cli(), "rl-eval", args)


def report_cli(*args: str) -> CliResult:
    """rl-report's console entry, in this process."""
    from rl_cli.commands.report import cli

    return run_in_process(lambda: cli(), "rl-report", args)


def export_cli(*args: str) -> CliResult:
    """rl-export's console entry, in this process."""
    from rl_cli.commands.export import cli

    return run_in_process(lambda: cli(), "rl-export", args)


def shared_fixture(item: pytest.Item) -> str | None:
    """The suite's own module- or session-scoped fixture that ``item`` uses, if any: its users must run one after
    another on one worker, or each worker (and each return to the module) makes the fixture again."""
    for name in item.fixturenames:
        definitions = item._fixtureinfo.name2fixturedefs.get(name)
        if not definitions or definitions[-1].scope == "function" or not definitions[-1].baseid.startswith("tests"):
            continue  # function-scoped, or pytest's and plugins' own (tmp_path_factory, worker_id)
        fixture = definitions[-1]
        return fixture.baseid if fixture.scope == "module" else f"{fixture.baseid}::{name}"
    return None


@pytest.hookimpl(trylast=True)  # after -m and -k have deselected: deal only the tests that will run
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Costliest first, dealt so that each pytest-xdist worker's first share costs about the same
    (tests/schedule.py): no worker runs the minutes-long learning runs one after another while the other has
    nothing left to do. The users of a shared fixture stay together (the one-step TD3 run's two, through a file
    lock; each module's own)."""
    from tests.schedule import load_costs, order

    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    items[:] = order(items, load_costs(), workers, is_slow=lambda item: item.get_closest_marker("slow") is not None,
                     group=shared_fixture)

"""torch's CPU threads: numbers that do not depend on how many there are, and a count that follows the machine.

Two facts decide speed on a small machine. A lone run is fastest with all cores and threads that spin while they
wait for the next matrix product; two runs whose threads spin on the same cores collapse (measured on a 2-core
machine, TD3 on Hopper: ~37 steps/s each against ~180 alone), while one thread each keeps ~130. No fixed setting
wins both, so by default a run follows the machine: ``ThreadGovernor`` samples, about once a second, how much CPU
other processes take, and steps down to fewer threads while they need the cores (one thread has no parallel
region, so nothing of it spins) and back up when they go. benchmarks/contention.py measures it.

That is only allowed because the thread count no longer changes a number: ``MKL_CBWR=AUTO,STRICT`` (MKL's
conditional numerical reproducibility), set on import before torch loads MKL, makes every matrix product give the
same bits at any thread count, and the few reductions whose split depends on the thread count (gradient norms)
are computed row by row (rl_cli/algorithms/optim.py). Strict mode does not cover every shape, though: on an AVX2 CPU
(AMD EPYC, measured) products of 2-10 rows, such as the actor's forward over several envs' observations, gave other bits
at 2 threads than at 1, so acting runs on one thread (``on_one_thread``): it gains nothing from more. The updates'
batches were invariant on both CPUs measured. tests/test_threads.py checks eval.csv bytes and train.csv losses at 1,
2 and 3 threads with every switch, and across a change of thread count mid-run.

A user's choice always wins: ``threads=N``, ``OMP_NUM_THREADS`` or ``MKL_NUM_THREADS`` fix the count, their own
``MKL_CBWR`` is kept, and their wait-policy variables are never touched. ``RL_CLI_THREAD_DEFAULTS=0`` turns off
what rl_cli sets on import (torch's own behaviour; the run's numbers then depend on the thread count again).
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from collections.abc import Callable, Iterator, Mapping, MutableMapping
from pathlib import Path

# RL_CLI_THREAD_DEFAULTS=0 turns the import-time defaults off (torch's behaviour, benchmarks' "before")
SWITCH = "RL_CLI_THREAD_DEFAULTS"
# matrix products give the same bits at every thread count (MKL reads this once, when torch loads it)
DEFAULTS = {"MKL_CBWR": "AUTO,STRICT"}
# a user who sets one of these has fixed the thread count; the governor leaves it alone
COUNT_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS")
# seconds between two looks at the machine's load
INTERVAL_S = 1.0
# another process using more than this share of a core (beyond whole free cores) takes a thread away from us
GIVE_WAY = 0.25


def thread_defaults(environ: Mapping[str, str]) -> dict[str, str]:
    """The variables rl_cli adds to ``environ``: those the user has not set, none when switched off."""
    if environ.get(SWITCH, "1") == "0":
        return {}
    return {name: value for name, value in DEFAULTS.items() if name not in environ}


def apply_thread_defaults(environ: MutableMapping[str, str] = os.environ) -> dict[str, str]:
    """Set the defaults in ``environ`` (the process environment); returns what was set."""
    chosen = thread_defaults(environ)
    environ.update(chosen)
    return chosen


def user_fixed_count(environ: Mapping[str, str] = os.environ) -> str | None:
    """The variable by which the user fixed torch's thread count, if any."""
    return next((name for name in COUNT_VARS if environ.get(name)), None)


def counts_invariant(precision: str = "fp32", environ: Mapping[str, str] = os.environ) -> bool:
    """Whether a run's numbers are the same at any thread count: MKL in strict CNR mode, fp32 matrix products
    (bf16 ones run in oneDNN, which MKL_CBWR does not govern)."""
    return "STRICT" in environ.get("MKL_CBWR", "").upper() and precision == "fp32"


_TORCH_DEFAULT: list[int] = []


@contextlib.contextmanager
def on_one_thread() -> Iterator[None]:
    """torch on one thread inside, its count restored after: for acting's small products (see the module text)."""
    import torch

    threads = torch.get_num_threads()
    if threads == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def cpu_kind() -> str:
    """What a run's last bits depend on besides the code: the CPU vendor and the kernels torch dispatches to
    (e.g. ``GenuineIntel-AVX512``, ``AuthenticAMD-AVX2``); MKL's strict mode is reproducible only within one kind."""
    import torch

    vendor = "unknown"
    with contextlib.suppress(OSError):
        vendor = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                       if line.startswith("vendor_id")), vendor)
    return f"{vendor}-{torch.backends.cpu.get_cpu_capability()}"


def torch_default_threads() -> int:
    """torch's own thread count in this process, read before anything here changed it."""
    if not _TORCH_DEFAULT:
        import torch

        _TORCH_DEFAULT.append(torch.get_num_threads())
    return _TORCH_DEFAULT[0]


def _machine_busy_s() -> float:
    """CPU seconds all processes have used since boot (user, nice, system, irq, softirq over all cores)."""
    with open("/proc/stat") as handle:
        fields = handle.readline().split()[1:8]
    user, nice, system, _idle, _iowait, irq, softirq = map(int, fields)
    return (user + nice + system + irq + softirq) / os.sysconf("SC_CLK_TCK")


def load_sampler() -> Callable[[], tuple[float, float, float]] | None:
    """A function giving (wall s, machine CPU s, this process's CPU s), or None where /proc/stat is missing."""
    try:
        _machine_busy_s()
    except (OSError, ValueError):
        return None
    return lambda: (time.monotonic(), _machine_busy_s(), time.process_time())


def threads_for_load(others: float, cores: int, most: int) -> int:
    """Threads to use while other processes take ``others`` cores: the free cores, at least one, at most ``most``."""
    return max(1, min(most, math.floor(cores - others + GIVE_WAY)))


class ThreadGovernor:
    """Sets torch's thread count from the machine's load, between ``1`` and ``most``; ``poll`` once per env step.

    It steps down as soon as one look shows other processes need the cores, and up only after two looks agree,
    so a brief burst elsewhere does not make it flap. ``fixed`` (a count the user or a launcher chose) never moves.
    """

    def __init__(self, most: int, fixed: bool = False, cores: int | None = None,
                 sample: Callable[[], tuple[float, float, float]] | None = None,
                 set_threads: Callable[[int], None] | None = None, interval_s: float = INTERVAL_S,
                 clock: Callable[[], float] = time.monotonic):
        import torch

        self.most, self.fixed, self.interval_s, self.clock = most, fixed, interval_s, clock
        self.cores = cores or os.cpu_count() or 1
        self.sample = None if fixed else (sample if sample is not None else load_sampler())
        self.set_threads = set_threads or torch.set_num_threads
        self.threads = most
        self.set_threads(most)
        self.last = self.sample() if self.sample is not None else None
        self.rising = 0  # consecutive looks that asked for more threads

    def poll(self) -> int:
        """Look at the load if a look is due and move the thread count; returns the count now in use."""
        if self.sample is None or self.clock() - self.last[0] < self.interval_s:
            return self.threads
        now = self.sample()
        elapsed = now[0] - self.last[0]
        others = max(0.0, (now[1] - self.last[1]) - (now[2] - self.last[2])) / elapsed
        self.last = now
        wanted = threads_for_load(others, self.cores, self.most)
        self.rising = self.rising + 1 if wanted > self.threads else 0
        if wanted < self.threads or self.rising >= 2:
            self.threads, self.rising = wanted, 0
            self.set_threads(wanted)
        return self.threads

    def describe(self) -> str:
        if self.sample is None:
            return f"{self.threads}"
        return f"1-{self.most}, following the machine's load"

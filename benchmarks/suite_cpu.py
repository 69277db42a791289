"""Where make test's time goes: the CPU seconds of every test (its own process's and its subprocesses'), by file.

CPU time is what bounds the suite on this 2-core machine (pytest-xdist keeps both cores busy, so the wall time is
about the total over 2), and unlike wall time it is little changed by other load, so it can be measured beside the
benchmark queue. Runs pytest with this file as a plugin, then prints the totals (all, slow, fast, the learning
runs), the figure per test file and the costliest tests.

    python benchmarks/suite_cpu.py                    # the whole suite, as make test runs it
    python benchmarks/suite_cpu.py -m "not slow"      # any pytest arguments
    python benchmarks/suite_cpu.py --save rows.json   # also keep every test's figure (first argument only)
    python benchmarks/suite_cpu.py --costs tests/cpu_seconds.json   # renew the figures the test order uses

It also prints the wall time and how busy the cores were (CPU seconds over wall time times cores): a suite that
leaves the cores idle (tests that sleep or wait) gains from more workers, a busy one only from cheaper tests.
"""

from __future__ import annotations

import collections
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

OUT_ENV = "RL_CLI_SUITE_CPU_DIR"


def _cpu_seconds() -> tuple[float, float]:
    own = resource.getrusage(resource.RUSAGE_SELF)
    children = resource.getrusage(resource.RUSAGE_CHILDREN)  # subprocesses the test waited for
    return own.ru_utime + own.ru_stime, children.ru_utime + children.ru_stime


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    """Record one test's CPU seconds (setup, call and teardown) to this worker's file."""
    own0, children0 = _cpu_seconds()
    yield
    own1, children1 = _cpu_seconds()
    row = {"test": item.nodeid, "cpu_s": own1 - own0 + children1 - children0,
           "slow": item.get_closest_marker("slow") is not None}
    with open(Path(os.environ[OUT_ENV]) / f"worker_{os.getpid()}.jsonl", "a") as handle:
        handle.write(json.dumps(row) + "\n")


def summary(rows: list[dict], wall_s: float, cores: int, top: int = 25) -> str:
    total = sum(r["cpu_s"] for r in rows)
    slow = sum(r["cpu_s"] for r in rows if r["slow"])
    learning = sum(r["cpu_s"] for r in rows if r["test"].startswith("tests/test_learning.py"))
    lines = [f"{len(rows)} tests, {total:.0f} CPU s: slow {slow:.0f}, fast {total - slow:.0f}, "
             f"learning runs {learning:.0f} ({100 * learning / max(total, 1e-9):.0f}%); "
             f"at {cores} busy cores at least {total / cores / 60:.1f} min of wall time",
             f"wall {wall_s / 60:.1f} min; the tests used {100 * total / max(wall_s * cores, 1e-9):.0f}% of "
             f"{cores} cores over it", "", "CPU s  tests  file"]
    by_file: dict[str, list[float]] = collections.defaultdict(list)
    for r in rows:
        by_file[r["test"].split("::")[0]].append(r["cpu_s"])
    for name, costs in sorted(by_file.items(), key=lambda kv: -sum(kv[1])):
        lines.append(f"{sum(costs):6.0f} {len(costs):5d}  {name}")
    lines += ["", f"the {top} costliest tests:"]
    for r in sorted(rows, key=lambda r: -r["cpu_s"])[:top]:
        lines.append(f"{r['cpu_s']:6.1f}  {'slow' if r['slow'] else 'fast'}  {r['test']}")
    return "\n".join(lines)


def main() -> int:
    repo = Path(__file__).resolve().parent.parent
    args = sys.argv[1:]
    save = costs = None
    if args[:1] in (["--save"], ["--costs"]):
        if len(args) < 2:
            sys.exit(f"suite_cpu.py: {args[0]} needs a file path, e.g. {args[0]} rows.json")
        if args[0] == "--save":
            save = Path(args[1])
        else:
            costs = Path(args[1])
        args = args[2:]
    with tempfile.TemporaryDirectory(prefix="suite_cpu_") as out:
        env = {**os.environ, OUT_ENV: out, "PYTHONPATH": os.pathsep.join(
            [str(Path(__file__).parent), *filter(None, [os.environ.get("PYTHONPATH")])])}
        env.setdefault("MUJOCO_GL", "egl")  # as the Makefile sets it
        args = args or ["-n", "2", "--dist", "worksteal"]
        start = time.monotonic()
        code = subprocess.run([sys.executable, "-m", "pytest", "-p", "suite_cpu", "-q", *args], cwd=repo,
                              env=env).returncode
        wall_s = time.monotonic() - start
        rows = [json.loads(line) for path in Path(out).glob("worker_*.jsonl") for line in path.open()]
    if save:
        save.write_text(json.dumps(rows, indent=0) + "\n")
    if costs:  # tests/schedule.py deals the tests between the xdist workers by these
        costs.write_text(json.dumps({r["test"]: round(r["cpu_s"], 1) for r in sorted(rows, key=lambda r: r["test"])},
                                    indent=0) + "\n")
    print(summary(rows, wall_s, os.cpu_count() or 1))
    return code


if __name__ == "__main__":
    sys.exit(main())

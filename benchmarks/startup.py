"""How fast rl-train answers an invalid override, and how long a tiny real run takes end to end, against
`python -c "import torch"` on the same machine.

The commands alternate in one invocation (the host's noise hits all alike); prints the medians and the ratio.
The goal (issue 12): the invalid override answers in under 0.6x the time torch alone takes to import. The tiny run
(Pendulum, 300 steps, 44 updates, one evaluation episode) is nearly all start-up: imports, building, the logs.

    python benchmarks/startup.py [--repeats 9]
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BIN = Path(sys.executable).parent
TINY_RUN = ["env=pendulum", "total_steps=300", "learning_starts=256", "eval.every=300", "eval.episodes=1",
            "log.progress=false", "threads=1"]


def wall(command: list[str]) -> float:
    start = time.perf_counter()
    subprocess.run(command, capture_output=True, check=False)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=9)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        cases = {
            "import torch": [sys.executable, "-c", "import torch"],
            "rl-train algo.tau=1.5": [str(BIN / "rl-train"), "algo.tau=1.5", f"hydra.run.dir={tmp}/run"],
            "rl-train seed=-1": [str(BIN / "rl-train"), "seed=-1", f"hydra.run.dir={tmp}/run"],
            "rl-train algo=nope": [str(BIN / "rl-train"), "algo=nope", f"hydra.run.dir={tmp}/run"],
            "rl-train, 300-step run": [str(BIN / "rl-train"), *TINY_RUN],  # each in a new run dir
        }
        runs = itertools.count()

        def timed(name: str) -> float:
            extra = [f"hydra.run.dir={tmp}/tiny{next(runs)}"] if name.endswith("run") else []
            return wall([*cases[name], *extra])

        for name in cases:  # warm the page cache
            timed(name)
        times: dict[str, list[float]] = {name: [] for name in cases}
        for _ in range(args.repeats):
            for name in cases:
                times[name].append(timed(name))
    torch_median = statistics.median(times["import torch"])
    print(f"{'command':28s} {'median s':>9s} {'min s':>7s} {'x import torch':>15s}")
    for name, values in times.items():
        median = statistics.median(values)
        print(f"{name:28s} {median:9.3f} {min(values):7.3f} {median / torch_median:15.2f}")


if __name__ == "__main__":
    main()

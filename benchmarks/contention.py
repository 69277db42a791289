"""Learning-phase steps/s of rl-train runs sharing this machine: one alone, 2 and 4 started together.

Each variant is a set of environment variables for the runs. Built in: ``shipped`` (no variables: what a user
gets, the thread count following the load), ``spin2`` (two threads fixed, spinning: the fastest fixed setting
alone), ``t1`` (one thread fixed: the robust fixed setting when shared) and ``passive`` (the previous default:
two threads that sleep at once, numbers tied to the thread count). Variants alternate within each repetition so
that host noise hits them alike; per-run medians over the log rows of the learning phase, then medians over
repetitions, are printed with the fractions the goals are stated in (each against the best fixed setting).

    python benchmarks/contention.py                      # shipped, spin2, t1; 1, 2 and 4 runs; 2 repetitions
    python benchmarks/contention.py --variant shipped --variant passive --counts 1
    python benchmarks/contention.py --variant s1000:OMP_NUM_THREADS=2,GOMP_SPINCOUNT=1000
"""

from __future__ import annotations

import argparse
import csv
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RL_TRAIN = Path(sys.executable).parent / "rl-train"
# the variables that decide how torch's threads wait; cleared so that the caller's shell does not leak in
THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "KMP_BLOCKTIME",
               "MKL_CBWR", "RL_CLI_THREAD_DEFAULTS")
BUILTIN = {"shipped": {}, "spin2": {"OMP_NUM_THREADS": "2", "OMP_WAIT_POLICY": "ACTIVE"},
           "t1": {"OMP_NUM_THREADS": "1"},
           "passive": {"RL_CLI_THREAD_DEFAULTS": "0", "OMP_WAIT_POLICY": "PASSIVE"}}
FIXED = ("spin2", "t1")  # the fixed settings whose best, per count, the goals compare with


def parse_variant(text: str) -> tuple[str, dict[str, str]]:
    """'label:VAR=VALUE,VAR=VALUE' (or a built-in label) -> (label, variables)."""
    if text in BUILTIN:
        return text, BUILTIN[text]
    label, _, assignments = text.partition(":")
    pairs = [a.split("=", 1) for a in assignments.split(",") if a]
    if not label or any(len(p) != 2 for p in pairs):
        raise SystemExit(f"--variant {text!r}: expected {', '.join(BUILTIN)} or label:VAR=VALUE[,VAR=VALUE]")
    return label, dict(pairs)


def run_together(count: int, variables: dict[str, str], args: argparse.Namespace, root: Path) -> list[float]:
    """Start ``count`` default rl-train runs at once; each one's median learning-phase steps/s."""
    env = {k: v for k, v in os.environ.items() if k not in THREAD_VARS}
    env.update(variables)
    log_every = args.steps // 5
    dirs = [root / f"run{i}" for i in range(count)]
    procs = []
    for run_dir in dirs:
        cmd = [str(RL_TRAIN), f"algo={args.algo}", f"env={args.env}", f"learning_starts={args.warmup}",
               f"total_steps={args.warmup + args.steps}", f"log.every={log_every}", "log.progress=false",
               "eval.every=100000000", "eval.episodes=1", "checkpoint.every=100000000", f"hydra.run.dir={run_dir}"]
        procs.append(subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True))
    for proc in procs:
        _, err = proc.communicate()
        if proc.returncode != 0:
            raise RuntimeError(f"rl-train failed ({proc.returncode}):\n{err[-2000:]}")
    medians = []
    for run_dir in dirs:
        with open(run_dir / "train.csv") as f:
            rows = list(csv.DictReader(f))
        # rows whose whole interval lies after the warm-up (sps already leaves evaluation time out)
        values = [float(r["sps"]) for r in rows if int(r["step"]) - log_every >= args.warmup]
        medians.append(statistics.median(values))
    return medians


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algo", default="td3")
    parser.add_argument("--env", default="hopper")
    parser.add_argument("--steps", type=int, default=2500, help="learning-phase steps per run")
    parser.add_argument("--warmup", type=int, default=1000, help="learning_starts")
    parser.add_argument("--counts", default="1,2,4", help="how many runs share the machine, comma-separated")
    parser.add_argument("--reps", type=int, default=2)
    parser.add_argument("--variant", action="append", help="a built-in or label:VAR=VALUE,...; repeatable")
    args = parser.parse_args()
    variants = dict(parse_variant(v) for v in (args.variant or ["shipped", "spin2", "t1"]))
    counts = [int(c) for c in args.counts.split(",")]
    print(f"machine: {os.cpu_count()} cores; rl-train algo={args.algo} env={args.env}, {args.steps} learning steps "
          f"after {args.warmup} warm-up; variants: " + "; ".join(f"{k} {v or '(no variables)'}"
                                                                 for k, v in variants.items()), flush=True)
    results: dict[tuple[str, int], list[list[float]]] = {}
    with tempfile.TemporaryDirectory(prefix="rl_cli_contention_") as tmp:
        for rep in range(args.reps):
            for count in counts:
                for label, variables in variants.items():
                    start = time.perf_counter()
                    medians = run_together(count, variables, args, Path(tmp) / f"{label}_{count}_{rep}")
                    results.setdefault((label, count), []).append(medians)
                    print(f"rep {rep} {label} x{count}: " + ", ".join(f"{m:.0f}" for m in medians)
                          + f" steps/s ({time.perf_counter() - start:.0f} s)", flush=True)

    lone = {label: statistics.median(statistics.median(r) for r in results[(label, 1)])
            for label in variants if (label, 1) in results}
    print("\nvariant  runs  each (median)  total  each/lone  total/lone  total/best fixed")
    for (label, count), reps in results.items():
        each = statistics.median(v for r in reps for v in r)
        total = statistics.median(sum(r) for r in reps)
        best = max((statistics.median(sum(r) for r in results[(f, count)]) for f in FIXED
                    if (f, count) in results), default=None)
        line = f"{label:8} {count:4}  {each:13.0f}  {total:5.0f}"
        line += f"  {each / lone[label]:9.0%}  {total / lone[label]:10.0%}" if label in lone else " " * 23
        if best:
            line += f"  {total / best:16.0%}"
        print(line)

if __name__ == "__main__":
    main()

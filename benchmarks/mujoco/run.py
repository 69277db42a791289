"""MuJoCo learning benchmark against the TD3 paper (Fujimoto et al. 2018), through rl-train's own multirun.

    python benchmarks/mujoco/run.py                      # TD3 then DDPG, Hopper + HalfCheetah, seeds 0-2, 300k
    python benchmarks/mujoco/run.py --algos td3 --jobs 2  # TD3 only
    python benchmarks/mujoco/run.py --algos ddpg --seeds 0,1  # DDPG with fewer seeds
    python benchmarks/mujoco/run.py --algos sac          # SAC, Hopper + HalfCheetah, seeds 0-2, 300k
    python benchmarks/mujoco/run.py --report-only        # rebuild the report from what has run so far

Settings are the paper's (the defaults: the seed's hyper-parameter table, 25k uniform warm-up steps, 10
deterministic eval episodes every 5k steps). The sweep lives in a fixed directory with resume=auto and frequent
checkpoints, so running the same command again continues every unfinished run where it stopped. Each algorithm is
its own sweep in ``<sweep-dir>/<algo>``, so the algorithms may run with different seed lists. Results (rl-report over
every finished run of all sweeps, each run's eval.csv, the table beside the paper's numbers) are copied to
benchmarks/mujoco/results/.
"""

from __future__ import annotations

import argparse
import csv
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
RESULTS = HERE / "results"
BIN = Path(sys.executable).parent

# Seed-mean TD3 return of the paper's published curves (10 seeds), as quoted in the issue
PAPER_TD3 = {"Hopper-v5": {100_000: 660, 300_000: 2410}, "HalfCheetah-v5": {100_000: 5513, 300_000: 7697}}
# Published SAC at 300k steps on the v4 tasks (10 seeds; the SAC baseline SimbaV2's authors publish), per issue 13
PUBLISHED_SAC_300K = {"Hopper-v5": 2160, "HalfCheetah-v5": 8593}


def sweep_command(args: argparse.Namespace, algo: str) -> list[str]:
    return [str(BIN / "rl-train"), "-m", "hydra/launcher=parallel", f"hydra.launcher.n_jobs={args.jobs}",
            f"algo={algo}", f"env={args.envs}", f"seed={args.seeds}", f"total_steps={args.steps}",
            f"checkpoint.every={args.checkpoint_every}", "resume=auto", "log.progress=false",
            f"hydra.sweep.dir={args.sweep_dir / algo}"]


def eval_at(run, step: int) -> float | None:
    """The run's eval return at ``step`` (None if it never evaluated there)."""
    returns = dict(zip(run.eval_steps, run.eval_returns, strict=True))
    return returns.get(step)


def train_hours(path: Path) -> float:
    """The run's in-loop wall time (train.csv's last time_s; a resumed run counts from its resume)."""
    with open(path / "train.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    return float(rows[-1]["time_s"]) / 3600 if rows else 0.0


def collect(args: argparse.Namespace, wall_s: float | None, commands: list[list[str]]) -> None:
    sys.path.insert(0, str(REPO))
    from rl_cli.report import report
    from rl_cli.runs import find_runs

    everything = find_runs(sorted(p for p in args.sweep_dir.iterdir() if p.is_dir()))
    runs = [r for r in everything if r.status == "finished"]
    waiting = [r for r in everything if r.status != "finished"]
    if not runs:
        print("no finished run yet", file=sys.stderr)
        return
    shutil.rmtree(RESULTS / "runs", ignore_errors=True)
    (RESULTS / "runs").mkdir(parents=True)
    for run in runs:
        shutil.copy(run.path / "eval.csv", RESULTS / "runs" / f"{run.algo}_{run.env_id}_seed{run.seed}.csv")
    report([r.path for r in runs], RESULTS)  # finished runs only; the others are listed below the table
    lines = ["| env | algo | seeds | mean at 100k | mean at 300k | per seed at 300k (wall time) "
             "| paper TD3 at 100k | at 300k | published SAC at 300k |",
             "|---|---|---|---|---|---|---|---|---|"]
    for env in sorted({r.env_id for r in runs}):
        for algo in sorted({r.algo for r in runs if r.env_id == env}):
            group = sorted((r for r in runs if r.env_id == env and r.algo == algo), key=lambda r: r.seed)
            cells = []
            for step in (100_000, 300_000):
                values = [v for v in (eval_at(r, step) for r in group) if v is not None]
                cells.append(f"{sum(values) / len(values):.0f}" if values else "-")
            per_seed = ", ".join(f"{r.final_return:.0f} (seed {r.seed}, {train_hours(r.path):.2f} h)" for r in group)
            paper = PAPER_TD3.get(env, {}) if algo == "td3" else {}
            sac = PUBLISHED_SAC_300K.get(env, "-") if algo == "sac" else "-"
            lines.append(f"| {env} | {algo} | {len(group)} | {cells[0]} | {cells[1]} | {per_seed} | "
                         f"{paper.get(100_000, '-')} | {paper.get(300_000, '-')} | {sac} |")
    if waiting:
        lines += ["", "Not finished yet (left out above): " + "; ".join(
            f"{r.algo} {r.env_id} seed {r.seed} at step {r.last_step}" for r in waiting)]
    table = "\n".join(lines) + "\n"
    (RESULTS / "table.md").write_text(table)
    with open(RESULTS / "sessions.log", "a") as log:
        log.write(f"{time.strftime('%Y-%m-%d %H:%M:%S %Z')}  host={platform.node()} cpus={os.cpu_count()} "
                  f"python={platform.python_version()}  wall_s={wall_s if wall_s is None else round(wall_s)}  "
                  f"commands: {' ; '.join(' '.join(c[1:]) for c in commands)}\n")
    print(table)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--algos", default="td3,ddpg")
    parser.add_argument("--envs", default="hopper,halfcheetah")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--steps", type=int, default=300_000)
    parser.add_argument("--jobs", type=int, default=2, help="runs in parallel (each takes cores // jobs threads)")
    parser.add_argument("--checkpoint-every", type=int, default=10_000)
    parser.add_argument("--sweep-dir", type=Path, default=REPO / "outputs" / "benchmark" / "mujoco")
    parser.add_argument("--report-only", action="store_true")
    args = parser.parse_args()
    commands = [sweep_command(args, algo) for algo in args.algos.split(",")]
    wall = None
    if not args.report_only:
        started = time.perf_counter()
        for command in commands:  # TD3 first: the order
            print(" ".join(command), flush=True)
            result = subprocess.run(command, cwd=REPO)
            if result.returncode != 0:
                print(f"the sweep exited with {result.returncode}; reporting what has run", file=sys.stderr)
                break
        wall = time.perf_counter() - started
    collect(args, wall, commands)


if __name__ == "__main__":
    main()

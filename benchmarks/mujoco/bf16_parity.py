"""Learning parity of precision=bf16: HalfCheetah-v5 TD3, seeds 0-2, beside the recorded fp32 runs.

    python benchmarks/mujoco/bf16_parity.py            # run (or continue) the bf16 sweep, then compare
    python benchmarks/mujoco/bf16_parity.py --compare-only

The bf16 runs use the fp32 runs' settings (the defaults, 2 joblib jobs so 1 torch thread each, as
benchmarks/mujoco/run.py ran them) and stop at --steps. Their eval.csv files are copied to
results/bf16_parity/; the comparison (per-seed returns at the last step, seed means, whether the bf16 mean lies
within the fp32 seeds' range) goes to results/bf16_parity/parity.md and the curves to curves.png.
"""

from __future__ import annotations

import argparse
import csv
import shutil
import statistics
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
FP32_RUNS = HERE / "results" / "runs"
OUT = HERE / "results" / "bf16_parity"
SEEDS = (0, 1, 2)


def read_returns(path: Path) -> dict[int, float]:
    with open(path, newline="") as handle:
        return {int(row["step"]): float(row["return_mean"]) for row in csv.DictReader(handle)}


def run_sweep(sweep_dir: Path, steps: int) -> None:
    cmd = [str(Path(sys.executable).parent / "rl-train"), "-m", "hydra/launcher=parallel", "hydra.launcher.n_jobs=2",
           "algo=td3", "env=halfcheetah", f"seed={','.join(map(str, SEEDS))}", f"total_steps={steps}",
           "precision=bf16", "checkpoint.every=10000", "resume=auto", "log.progress=false",
           f"hydra.sweep.dir={sweep_dir}"]
    print(" ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, cwd=REPO)


def copy_runs(sweep_dir: Path) -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    for seed in SEEDS:
        matches = [d for d in sweep_dir.glob("*") if d.is_dir() and f"seed={seed}," in d.name + ","]
        for run in matches:
            if (run / "eval.csv").exists():
                shutil.copyfile(run / "eval.csv", OUT / f"td3_bf16_HalfCheetah-v5_seed{seed}.csv")


def compare(steps: int) -> str:
    fp32 = {s: read_returns(FP32_RUNS / f"td3_HalfCheetah-v5_seed{s}.csv") for s in SEEDS}
    bf16 = {s: read_returns(path) for s in SEEDS
            if (path := OUT / f"td3_bf16_HalfCheetah-v5_seed{s}.csv").exists()}
    done = {s: r for s, r in bf16.items() if steps in r}
    lines = [f"| seed | fp32 at {steps // 1000}k | bf16 at {steps // 1000}k |", "|---|---|---|"]
    for s in SEEDS:
        lines.append(f"| {s} | {fp32[s][steps]:.0f} | {done[s][steps]:.0f} |" if s in done
                     else f"| {s} | {fp32[s][steps]:.0f} | (not finished) |")
    fp32_at = [fp32[s][steps] for s in SEEDS]
    lines.append(f"| mean | {statistics.mean(fp32_at):.0f} | "
                 + (f"{statistics.mean(r[steps] for r in done.values()):.0f} |" if done else "|"))
    if len(done) == len(SEEDS):
        mean = statistics.mean(r[steps] for r in done.values())
        inside = min(fp32_at) <= mean <= max(fp32_at)
        lines.append("")
        lines.append(f"bf16 mean {mean:.0f}; fp32 seeds span {min(fp32_at):.0f} .. {max(fp32_at):.0f}: "
                     + ("inside the fp32 spread." if inside else "outside the fp32 spread."))
    _plot(fp32, bf16, steps)
    return "\n".join(lines)


def _plot(fp32: dict, bf16: dict, steps: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for label, runs, color in (("fp32", fp32, "tab:blue"), ("bf16", bf16, "tab:orange")):
        for i, (seed, returns) in enumerate(sorted(runs.items())):
            xs = [x for x in sorted(returns) if x <= steps]
            ax.plot(xs, [returns[x] for x in xs], color=color, alpha=0.8, linestyle=["-", "--", ":"][seed % 3],
                    label=f"{label} seed {seed}" if i < 3 else None)
    ax.set_xlabel("env steps")
    ax.set_ylabel("eval return (10 episodes)")
    ax.set_title("TD3 HalfCheetah-v5: precision=bf16 beside fp32")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(OUT / "curves.png", dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--sweep-dir", type=Path, default=REPO / "outputs" / "benchmark" / "bf16_parity" / "td3")
    parser.add_argument("--compare-only", action="store_true")
    args = parser.parse_args()
    if not args.compare_only:
        run_sweep(args.sweep_dir, args.steps)
    if args.sweep_dir.exists():
        copy_runs(args.sweep_dir)
    table = compare(args.steps)
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "parity.md").write_text(table + "\n")
    print(table)


if __name__ == "__main__":
    main()

"""Learning parity of precision=bf16: HalfCheetah-v5 TD3 at 100k steps, bf16 seeds 0-5 beside fp32 seeds 0-5.

    python benchmarks/mujoco/bf16_parity.py            # run (or continue) the two sweeps, then compare
    python benchmarks/mujoco/bf16_parity.py --compare-only

fp32 seeds 0-2 are the benchmark's recorded runs (results/runs/, 300k-step runs read at --steps); seeds 3-5 have no
recorded run, so this script runs them at fp32 and bf16 in one sweep (the two precisions then share the machine
alike), and bf16 seeds 0-2 in another. Every run uses the fp32 benchmark's settings (the defaults, 2 joblib jobs so
1 torch thread each, as benchmarks/mujoco/run.py ran them) and stops at --steps. The runs' eval.csv files are
copied to results/bf16_parity/; the comparison (per-seed returns at --steps and averaged over the last five
evaluations, means, the difference of the means with its standard error) goes to results/bf16_parity/parity.md
and the curves to curves.png.
"""

from __future__ import annotations

import argparse
import csv
import math
import shutil
import statistics
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
FP32_RUNS = HERE / "results" / "runs"
OUT = HERE / "results" / "bf16_parity"
SWEEPS = REPO / "outputs" / "benchmark" / "bf16_parity"
RECORDED_SEEDS = (0, 1, 2)
NEW_SEEDS = (3, 4, 5)
# (sweep directory under SWEEPS, precisions, seeds): fp32 seeds 0-2 are recorded already
SWEEP_PLAN = (("td3", ("bf16",), RECORDED_SEEDS), ("td3_seeds3-5", ("fp32", "bf16"), NEW_SEEDS))
LAST_EVALS = 5


def read_returns(path: Path) -> dict[int, float]:
    with open(path, newline="") as handle:
        return {int(row["step"]): float(row["return_mean"]) for row in csv.DictReader(handle)}


def run_sweep(sweep_dir: Path, precisions: tuple[str, ...], seeds: tuple[int, ...], steps: int) -> None:
    cmd = [str(Path(sys.executable).parent / "rl-train"), "-m", "hydra/launcher=parallel", "hydra.launcher.n_jobs=2",
           "algo=td3", "env=halfcheetah", f"precision={','.join(precisions)}", f"seed={','.join(map(str, seeds))}",
           f"total_steps={steps}", "checkpoint.every=10000", "resume=auto", "log.progress=false",
           f"hydra.sweep.dir={sweep_dir}"]
    print(" ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, cwd=REPO)


def copy_runs(sweep_dir: Path) -> None:
    """Copy each finished job's eval.csv, named by the precision and seed its index.csv row gives."""
    OUT.mkdir(parents=True, exist_ok=True)
    with open(sweep_dir / "index.csv", newline="") as handle:
        for row in csv.DictReader(handle):
            overrides = dict(item.split("=", 1) for item in row["overrides"].split())
            source = sweep_dir / row["dir"] / "eval.csv"
            if source.exists():
                name = f"td3_{overrides.get('precision', 'fp32')}_HalfCheetah-v5_seed{overrides['seed']}.csv"
                shutil.copyfile(source, OUT / name)


def fp32_path(seed: int) -> Path:
    recorded = FP32_RUNS / f"td3_HalfCheetah-v5_seed{seed}.csv"
    return recorded if seed in RECORDED_SEEDS else OUT / f"td3_fp32_HalfCheetah-v5_seed{seed}.csv"


def last_mean(returns: dict[int, float], steps: int) -> float:
    return statistics.mean([returns[s] for s in sorted(returns) if s <= steps][-LAST_EVALS:])


def _difference(bf16: list[float], fp32: list[float]) -> str:
    """bf16 mean less fp32 mean, with Welch's standard error (unpaired: a seed's runs part at the first update)."""
    diff = statistics.mean(bf16) - statistics.mean(fp32)
    se = math.sqrt(statistics.variance(bf16) / len(bf16) + statistics.variance(fp32) / len(fp32))
    return f"{diff:+.0f} (standard error {se:.0f}, so {diff / se:+.1f} standard errors)"


def compare(steps: int) -> str:
    seeds = RECORDED_SEEDS + NEW_SEEDS
    runs = {"fp32": {s: read_returns(p) for s in seeds if (p := fp32_path(s)).exists()},
            "bf16": {s: read_returns(p) for s in seeds
                     if (p := OUT / f"td3_bf16_HalfCheetah-v5_seed{s}.csv").exists()}}
    done = {name: {s: r for s, r in by_seed.items() if steps in r} for name, by_seed in runs.items()}
    k = steps // 1000
    lines = [f"| seed | fp32 at {k}k | bf16 at {k}k | fp32, mean of the last {LAST_EVALS} evals | bf16, same |",
             "|---|---|---|---|---|"]
    for s in seeds:
        cells = [f"{done[p][s][steps]:.0f}" if s in done[p] else "(not finished)" for p in ("fp32", "bf16")]
        cells += [f"{last_mean(done[p][s], steps):.0f}" if s in done[p] else "" for p in ("fp32", "bf16")]
        lines.append(f"| {s}{'' if s in RECORDED_SEEDS else ' (new)'} | " + " | ".join(cells) + " |")
    finals = {p: [r[steps] for r in done[p].values()] for p in done}
    lasts = {p: [last_mean(r, steps) for r in done[p].values()] for p in done}
    if all(len(finals[p]) >= 2 for p in finals):
        lines.append("| mean | " + " | ".join(f"{statistics.mean(finals[p]):.0f}" for p in ("fp32", "bf16")) + " | "
                     + " | ".join(f"{statistics.mean(lasts[p]):.0f}" for p in ("fp32", "bf16")) + " |")
        lines += ["", f"bf16 less fp32 at {k}k: {_difference(finals['bf16'], finals['fp32'])}; "
                      f"over the last {LAST_EVALS} evals: {_difference(lasts['bf16'], lasts['fp32'])}.",
                  f"fp32 seeds span {min(finals['fp32']):.0f} .. {max(finals['fp32']):.0f} at {k}k, "
                  f"bf16 seeds {min(finals['bf16']):.0f} .. {max(finals['bf16']):.0f}."]
    _plot(runs, steps)
    return "\n".join(lines)


def _plot(runs: dict[str, dict[int, dict[int, float]]], steps: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for name, color in (("fp32", "tab:blue"), ("bf16", "tab:orange")):
        for i, returns in enumerate(runs[name].values()):
            xs = [x for x in sorted(returns) if x <= steps]
            ax.plot(xs, [returns[x] for x in xs], color=color, alpha=0.6, linewidth=1,
                    label=name if i == 0 else None)
    ax.set_xlabel("env steps")
    ax.set_ylabel("eval return (10 episodes)")
    ax.set_title("TD3 HalfCheetah-v5: precision=bf16 beside fp32, one line per seed")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(OUT / "curves.png", dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--compare-only", action="store_true")
    args = parser.parse_args()
    for name, precisions, seeds in SWEEP_PLAN:
        if not args.compare_only:
            run_sweep(SWEEPS / name, precisions, seeds, args.steps)
        if (SWEEPS / name / "index.csv").exists():
            copy_runs(SWEEPS / name)
    table = compare(args.steps)
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "parity.md").write_text(table + "\n")
    print(table)


if __name__ == "__main__":
    main()

"""What n-step returns cost: learning-phase env steps/s with algo.n_step=1 and algo.n_step=3, side by side.

Each measurement is a fresh subprocess training rl_cli (Hopper-v5 by default, 256-256, batch 256, one update per
step); the two settings alternate within every repetition (1, 3, 1, 3, ...) so that machine noise hits both alike,
and the medians and their ratio are printed. Then, in this process, it times buffer.sample(256) alone and a TD3
sample + update step on a filled 100k-row buffer, n = 1 and 3 alternating block by block, in CPU time (the n-step
walk at sample time is the only difference).

    python benchmarks/nstep_sps.py                      # TD3, DDPG and SAC, 3 repetitions
    python benchmarks/nstep_sps.py --algos td3 --reps 5 --steps 1000
    python benchmarks/nstep_sps.py --skip-train         # only the in-process timings (a minute)
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import rl_cli.training.threads  # noqa: F401  (sets rl_cli's thread defaults, MKL_CBWR, in os.environ; the workers inherit them)

N_STEPS = (1, 3)


def worker(args: argparse.Namespace) -> float:
    """Median steps/s of train.csv rows that lie wholly after the warm-up (eval time is excluded from sps)."""
    import torch
    from hydra import compose, initialize_config_dir

    from rl_cli.config.paths import CONF_DIR
    from rl_cli.config.schema import register_schemas
    from rl_cli.training.build import build
    from rl_cli.training.loop import train_loop

    register_schemas()
    total = args.warmup + args.steps
    overrides = [f"algo={args.algo}", f"env={args.env}", f"threads={args.threads}", f"algo.n_step={args.n_step}",
                 f"learning_starts={args.warmup}", f"total_steps={total}", f"eval.every={10 * total}",
                 "eval.episodes=1", "log.progress=false", f"log.every={args.steps // 4}",
                 f"checkpoint.every={10 * total}"]
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose(config_name="train", overrides=overrides)
    run_dir = Path(args.run_dir)
    components, settings = build(cfg, run_dir)
    torch.set_num_threads(args.threads)
    train_loop(components, settings)
    components.close()
    rows = [line.split(",") for line in (run_dir / "train.csv").read_text().splitlines()]
    step, sps = rows[0].index("step"), rows[0].index("sps")
    return statistics.median(float(r[sps]) for r in rows[1:] if int(r[step]) - args.steps // 4 >= args.warmup)


def measure(args: argparse.Namespace, algo: str, n_step: int, run_dir: Path) -> float:
    cmd = [sys.executable, __file__, "--worker", "--algo", algo, "--n-step", str(n_step), "--env", args.env,
           "--threads", str(args.threads), "--steps", str(args.steps), "--warmup", str(args.warmup),
           "--run-dir", str(run_dir)]
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads)}
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"worker {algo} n_step={n_step} failed:\n{out.stderr[-3000:]}")
    return float(out.stdout.strip().splitlines()[-1])


def filled_buffer(n: int, rows: int = 100_000) -> object:
    """A Hopper-sized buffer (obs 11, act 3) of ``rows`` rows: 1000-step episodes that end in a time limit."""
    import numpy as np

    from rl_cli.replay.buffer import ReplayBuffer

    rng = np.random.default_rng(0)
    buffer = ReplayBuffer(rows, 11, 3, seed=0, n_step=n, gamma=0.99)
    for t in range(rows - 200):
        ended = np.array([t % 1000 == 999])
        final = None
        if ended[0]:  # gymnasium's final_obs: an object array of per-env observations
            final = np.empty(1, dtype=object)
            final[0] = rng.normal(size=11)
        buffer.add(rng.normal(size=(1, 11)), rng.uniform(-1, 1, (1, 3)), rng.normal(size=1),
                   np.zeros(1, dtype=bool), ended, final)
    return buffer


def inprocess_cost(threads: int, blocks: int = 10, per_block: int = 50) -> dict[str, dict[int, float]]:
    """Milliseconds of CPU time per buffer.sample(256) and per TD3 update step (sample + update, 256-256), n = 1
    and 3 alternating block by block. CPU time, not wall time: on a shared machine it is what the other
    processes disturb least."""
    import torch

    from rl_cli.algorithms.networks import Actor, CriticEnsemble
    from rl_cli.algorithms.normalizer import ObsNormalizer
    from rl_cli.algorithms.td3.agent import TD3Agent

    torch.set_num_threads(threads)
    buffers = {n: filled_buffer(n) for n in N_STEPS}
    agents = {n: TD3Agent(Actor(11, 3, [256, 256]), CriticEnsemble(11, 3, [256, 256], 2), ObsNormalizer(11),
                          gamma=0.99, tau=0.005, policy_delay=2, target_noise=0.2, target_noise_clip=0.5,
                          lr_actor=3e-4, lr_critic=3e-4) for n in N_STEPS}
    times: dict[str, dict[int, list[float]]] = {"sample": {n: [] for n in N_STEPS}, "step": {n: [] for n in N_STEPS}}
    for n in N_STEPS:  # warm up the allocator and the kernels
        for _ in range(10):
            agents[n].update(buffers[n].sample(256))
    for _ in range(blocks):
        for n in N_STEPS:
            start = time.process_time()
            for _ in range(per_block):
                buffers[n].sample(256)
            times["sample"][n].append((time.process_time() - start) / per_block * 1e3)
            start = time.process_time()
            for _ in range(per_block):
                agents[n].update(buffers[n].sample(256))
            times["step"][n].append((time.process_time() - start) / per_block * 1e3)
    return {what: {n: statistics.median(v) for n, v in per_n.items()} for what, per_n in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--algo", default="td3", help=argparse.SUPPRESS)
    parser.add_argument("--n-step", type=int, default=1, help=argparse.SUPPRESS)
    parser.add_argument("--run-dir", default="", help=argparse.SUPPRESS)
    parser.add_argument("--algos", default="td3,ddpg,sac", help="the algorithms to measure, in order")
    parser.add_argument("--env", default="hopper", help="a conf/env option")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", type=int, default=2000, help="learning-phase steps per measurement")
    parser.add_argument("--warmup", type=int, default=1000)
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--skip-train", action="store_true", help="only the in-process sample/update timings")
    args = parser.parse_args()
    if args.worker:
        print(worker(args))
        return

    tmp = Path(tempfile.mkdtemp(prefix="rl_cli_nstep_"))
    print(f"machine: {os.cpu_count()} cores, threads={args.threads}" + ("" if args.skip_train else
          f", env={args.env}, 256-256, batch 256, 1 update/step, learning phase {args.steps} steps after "
          f"{args.warmup} warm-up, {args.reps} repetitions, n_step {N_STEPS[0]}/{N_STEPS[1]} alternating"),
          flush=True)
    for algo in [] if args.skip_train else args.algos.split(","):
        sps: dict[int, list[float]] = {n: [] for n in N_STEPS}
        for rep in range(args.reps):
            for n in N_STEPS:
                sps[n].append(measure(args, algo, n, tmp / f"{algo}_n{n}_{rep}"))
        one, three = (statistics.median(sps[n]) for n in N_STEPS)
        runs = {n: ", ".join(f"{v:.0f}" for v in sps[n]) for n in N_STEPS}
        print(f"{algo}: n_step=1 {one:.0f} steps/s (runs {runs[1]}) | n_step=3 {three:.0f} (runs {runs[3]}) | "
              f"ratio n3/n1 {three / one:.3f}", flush=True)
    cost = inprocess_cost(args.threads)
    sample, step = cost["sample"], cost["step"]
    print(f"in-process CPU time, 100k-row buffer: buffer.sample(256) n_step=1 {sample[1]:.3f} ms, n_step=3 "
          f"{sample[3]:.3f} ms | TD3 sample + update n_step=1 {step[1]:.2f} ms, n_step=3 {step[3]:.2f} ms, "
          f"ratio {step[3] / step[1]:.3f}", flush=True)


if __name__ == "__main__":
    main()

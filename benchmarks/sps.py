"""Learning-phase env steps/s of rl_cli TD3/DDPG/SAC against Stable-Baselines3, side by side on this machine
(and of TD7, which SB3 does not have, beside rl_cli's TD3).

Each measurement runs in a fresh subprocess with the same env, network sizes, batch, update ratio and thread count,
and the libraries alternate A/B/A/B so that machine noise hits both alike; medians and ratios are printed. It also
times the GEMM floor (only the matrix products one TD3/DDPG update cannot avoid), the replay buffer's bytes per
transition and resident memory for a 1M Humanoid-sized buffer, and rl_cli's scaling with batch, width and num_envs.
rl_cli also runs with precision=bf16, at the default sizes and at 1024-1024 with batch 512 (against fp32 and SB3).
The headline comes first: each library as shipped (no thread setting at all: rl_cli's count follows the load, SB3
keeps torch's default), then the equal-settings comparison (both at --threads, under the same variables).

    python benchmarks/sps.py                # everything (needs the `bench` extra for SB3)
    python benchmarks/sps.py --quick        # fewer steps and repetitions
    python benchmarks/sps.py --algos sac --skip-scaling   # SAC beside SB3's SAC only
    python benchmarks/sps.py --skip-bf16    # fp32 only (precision=bf16 is measured at default and 1024-1024 sizes)
    python benchmarks/sps.py --only-wide --skip-sb3   # rl_cli bf16 against fp32 at 1024-1024 only
    python benchmarks/sps.py --algos td3,td7 --skip-sb3 --skip-scaling   # TD7 beside TD3, fp32 and bf16
    python benchmarks/sps.py --algos td3,td7 --skip-sb3 --skip-scaling --skip-shipped --skip-wide --threads 1
                                            # the same at equal settings only, default sizes, one thread
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

# variables that change how torch's threads run; the caller's shell must not leak them into a measurement (rl_cli
# is imported only where it runs: importing it sets its defaults, which SB3 as shipped must not get)
THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "KMP_BLOCKTIME",
               "MKL_CBWR", "RL_CLI_THREAD_DEFAULTS")
# what rl_cli sets on import (rl_cli/training/threads.py DEFAULTS), given to both libraries in the equal-settings runs
RL_CLI_DEFAULTS = {"MKL_CBWR": "AUTO,STRICT"}

HERE = Path(__file__).resolve().parent
ENV_ID = "Hopper-v5"
SB3_ALGOS = ("td3", "ddpg", "sac")  # TD7 has no SB3 counterpart


def widths(algo: str, hidden: int) -> list[str]:
    """Hidden layers ``hidden`` wide: through the network group, or the algorithm's own width keys where it builds
    its own networks (TD7, which refuses a network value other than the default). Its embeddings (zs_dim) keep
    their width: sps.py compares layer widths."""
    from rl_cli.algorithms import algorithm, algorithms

    spec = algorithm(algo) if algo in algorithms() else None  # ddpg: a td3 configuration, the network group's
    own = [key for key in spec.width_keys if key.endswith("_hidden")] if spec else []
    return [f"algo.{key}={hidden}" for key in own] if own else [f"network.hidden_sizes=[{hidden},{hidden}]"]


# ----------------------------------------------------------------------------------------------- workers
def _worker_rl_cli(args: argparse.Namespace) -> float:
    import torch
    from hydra import compose, initialize_config_dir

    from rl_cli.config.paths import CONF_DIR
    from rl_cli.config.schema import register_schemas
    from rl_cli.training.build import build
    from rl_cli.training.loop import train_loop

    register_schemas()
    shipped = args.threads == 0  # as a user runs it: no threads= at all
    overrides = [
        f"algo={args.algo}", "env=hopper", f"env.num_envs={args.num_envs}",
        *([] if shipped else [f"threads={args.threads}"]),
        f"learning_starts={args.warmup}", f"total_steps={args.warmup + args.steps}",
        f"algo.batch_size={args.batch}",
        *widths(args.algo, args.hidden),
        f"eval.every={10 * (args.warmup + args.steps)}", "eval.episodes=1", "log.progress=false",
        f"log.every={args.steps // 4}", f"checkpoint.every={10 * (args.warmup + args.steps)}",
        f"compile={str(args.compile).lower()}", f"precision={args.precision}",
    ]
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose(config_name="train", overrides=overrides)
    run_dir = Path(args.run_dir)
    components, settings = build(cfg, run_dir)
    if not shipped:
        torch.set_num_threads(args.threads)
    train_loop(components, settings)
    components.close()
    rows = (run_dir / "train.csv").read_text().splitlines()
    header = rows[0].split(",")
    sps_col = header.index("sps")
    steps_col = header.index("step")
    # rows entirely after the warm-up: the learning phase (eval time is excluded from sps already)
    learning = [r.split(",") for r in rows[1:] if int(r.split(",")[steps_col]) - args.steps // 4 >= args.warmup]
    if cfg.update_schedule == "episode":  # updates in bursts at episode ends: a row's rate says little, the phase's
        time_col = header.index("time_s")
        first, last = learning[0], learning[-1]
        return (int(last[steps_col]) - int(first[steps_col])) / (float(last[time_col]) - float(first[time_col]))
    return statistics.median(float(r[sps_col]) for r in learning)


def _worker_sb3(args: argparse.Namespace) -> float:
    import gymnasium as gym
    import numpy as np
    import torch
    from stable_baselines3 import DDPG, SAC, TD3
    from stable_baselines3.common.noise import NormalActionNoise

    if args.threads:  # 0: as shipped, torch's default
        torch.set_num_threads(args.threads)
    env = gym.make(ENV_ID)
    act_dim = env.action_space.shape[0]
    shared = {"learning_rate": 3e-4, "buffer_size": 1_000_000, "learning_starts": args.warmup,
              "batch_size": args.batch, "tau": 0.005, "gamma": 0.99, "train_freq": 1, "gradient_steps": 1,
              "policy_kwargs": {"net_arch": [args.hidden, args.hidden]}, "seed": 0, "device": "cpu", "verbose": 0}
    if args.algo == "sac":  # SB3's defaults are the SAC papers': learned temperature from 1.0, target -|A|
        model = SAC("MlpPolicy", env, ent_coef="auto", **shared)
    else:
        cls = TD3 if args.algo == "td3" else DDPG
        model = cls("MlpPolicy", env, action_noise=NormalActionNoise(np.zeros(act_dim), 0.1 * np.ones(act_dim)),
                    **shared)
    model.learn(total_timesteps=args.warmup + 100)  # warm-up plus a few updates
    start = time.perf_counter()
    model.learn(total_timesteps=args.steps, reset_num_timesteps=False)
    return args.steps / (time.perf_counter() - start)


def _worker_gemm_floor(args: argparse.Namespace) -> float:
    """Seconds per update of only the matrix products of one TD3 (n=2, d=2) or DDPG (n=1, d=1) update."""
    import gymnasium as gym
    import torch

    torch.set_num_threads(args.threads)
    env = gym.make(ENV_ID)
    obs, act = env.observation_space.shape[0], env.action_space.shape[0]
    b, h = args.batch, args.hidden
    n, d = (2, 2) if args.algo == "td3" else (1, 1)
    actor_fwd = [(b, obs, h), (b, h, h), (b, h, act)]
    critic_fwd = [(b, obs + act, h), (b, h, h), (b, h, 1)]
    # backward of a linear layer y = x W: dW = x^T g (k x m x n) and dx = g W^T (m x n x k)
    def weight_grads(layers):
        return [(k, m, nn) for m, k, nn in layers]

    def input_grads(layers):
        return [(m, nn, k) for m, k, nn in layers]

    every_update = actor_fwd + n * critic_fwd  # target actor and target critics
    every_update += n * critic_fwd + n * weight_grads(critic_fwd) + n * input_grads(critic_fwd[1:])
    # actor step: actor fwd, Q1 fwd, dQ1/da (input grads incl. the first layer), actor weight + input grads
    actor_step = actor_fwd + critic_fwd + input_grads(critic_fwd) + weight_grads(actor_fwd) + \
        input_grads(actor_fwd[1:])

    dtype = torch.bfloat16 if args.precision == "bf16" else torch.float32

    def make(shapes):
        return [(torch.randn(m, k, dtype=dtype), torch.randn(k, nn, dtype=dtype)) for m, k, nn in shapes]

    pairs_update, pairs_actor = make(every_update), make(actor_step)

    def run(pairs, reps):
        for _ in range(reps):
            for x, w in pairs:
                torch.mm(x, w)

    run(pairs_update, 50)
    run(pairs_actor, 50)
    reps, timings = 200, []
    for _ in range(5):
        start = time.perf_counter()
        run(pairs_update, reps)
        mid = time.perf_counter()
        run(pairs_actor, reps)
        end = time.perf_counter()
        timings.append((mid - start) / reps + (end - mid) / reps / d)
    flops = sum(2 * m * k * nn for m, k, nn in every_update) + sum(2 * m * k * nn for m, k, nn in actor_step) / d
    print(json.dumps({"mflop": flops / 1e6}), file=sys.stderr)
    return statistics.median(timings)


def _worker_buffer_memory(args: argparse.Namespace) -> float:
    """Resident bytes added by a filled 1M-transition Humanoid-sized (obs 348, act 17) buffer."""
    from rl_cli.replay.buffer import ReplayBuffer

    def rss() -> int:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
        return 0

    before = rss()
    buffer = ReplayBuffer(1_000_000, 348, 17, num_envs=1)
    for tensor in (buffer.obs, buffer.act, buffer.rew, buffer.terminated, buffer.next_row, buffer.sampleable):
        tensor.fill_(1)  # touch every page
    print(json.dumps({"nbytes": buffer.nbytes()}), file=sys.stderr)
    return float(rss() - before)


WORKERS = {"rl_cli": _worker_rl_cli, "sb3": _worker_sb3, "gemm": _worker_gemm_floor, "memory": _worker_buffer_memory}


# ----------------------------------------------------------------------------------------------- driver
def _runs(values: list[float]) -> str:
    return f"{statistics.median(values):.0f} (runs {', '.join(f'{v:.0f}' for v in values)})"


def as_shipped(algo: str, params: dict, args: argparse.Namespace, tmp: Path) -> dict[str, list[float]]:
    """The headline: rl_cli and SB3 each as a user gets them (no thread setting), alternating."""
    ours, theirs = [], []
    for rep in range(args.reps):
        ours.append(measure("rl_cli", algo=algo, num_envs=1, run_dir=tmp / f"shipped_{algo}_{rep}",
                            precision="fp32", **{**params, "threads": 0})[0])
        if not args.skip_sb3 and algo in SB3_ALGOS:
            theirs.append(measure("sb3", algo=algo, **{**params, "threads": 0})[0])
    line = f"as shipped {algo}: rl_cli {_runs(ours)} steps/s"
    if theirs:
        line += f" | SB3 {_runs(theirs)} | ratio {statistics.median(ours) / statistics.median(theirs):.2f}x"
    print(line, flush=True)
    return {"rl_cli_shipped": ours, "sb3_shipped": theirs}


def compare(algo: str, params: dict, args: argparse.Namespace, tmp: Path, label: str) -> dict[str, list[float]]:
    """rl_cli fp32, rl_cli bf16 and SB3 alternating (A/B/C per repetition); prints medians, ratios, GEMM floors."""
    variants = ["fp32"] + ([] if args.skip_bf16 else ["bf16"])
    ours: dict[str, list[float]] = {v: [] for v in variants}
    theirs: list[float] = []
    for rep in range(args.reps):
        for precision in variants:
            run_dir = tmp / f"{label.strip()}{algo}_{precision}_{rep}"
            ours[precision].append(measure("rl_cli", algo=algo, num_envs=1, run_dir=run_dir, precision=precision,
                                           **params)[0])
        if not args.skip_sb3 and algo in SB3_ALGOS:
            theirs.append(measure("sb3", algo=algo, **params)[0])
    fp32 = statistics.median(ours["fp32"])
    line = f"{label}{algo}: rl_cli {_runs(ours['fp32'])} steps/s"
    if theirs:
        line += f" | SB3 {_runs(theirs)} | ratio {fp32 / statistics.median(theirs):.2f}x"
    if "bf16" in ours:
        bf16 = statistics.median(ours["bf16"])
        line += f" | rl_cli bf16 {_runs(ours['bf16'])} = {bf16 / fp32:.2f}x fp32"
    if algo in ("td3", "ddpg"):  # the floor model counts TD3/DDPG's matrix products
        for precision in variants:
            if precision == "bf16" and not native_bf16():
                line += " | bf16 GEMM floor not measured (no bf16 units: emulated products take hours)"
                continue
            floor_s, info = measure("gemm", algo=algo, precision=precision, **params)
            med = statistics.median(ours[precision])
            line += (f" | {precision} GEMM floor {floor_s * 1e3:.2f} ms/update ({info['mflop']:.0f} MFLOP) = "
                     f"{1 / floor_s:.0f} steps/s, rl_cli {precision} at {med * floor_s:.0%} of it")
    print(line, flush=True)
    return {**{f"rl_cli_{k}": v for k, v in ours.items()}, "sb3": theirs}



def native_bf16() -> bool:
    """Whether the CPU multiplies bf16 in hardware (AVX512-BF16 or AMX); elsewhere a bf16 torch.mm is emulated."""
    try:
        flags = Path("/proc/cpuinfo").read_text().split()
    except OSError:
        return True  # unknown: measure it
    return "avx512_bf16" in flags or "amx_bf16" in flags


def measure(kind: str, **kw) -> tuple[float, dict]:
    cmd = [sys.executable, __file__, "--worker", kind]
    for key, value in kw.items():
        cmd += [f"--{key.replace('_', '-')}", str(value)]
    # threads 0: as shipped, no thread variable at all; otherwise both libraries at that count under the variables
    # rl_cli sets on import (rl_cli/training/threads.py), so that the settings are equal
    env = {k: v for k, v in os.environ.items() if k not in THREAD_VARS}
    if kw.get("threads", 2):
        env.update({"OMP_NUM_THREADS": str(kw.get("threads", 2)), **RL_CLI_DEFAULTS})
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"{kind} worker failed:\n{out.stderr[-3000:]}")
    extra = {}
    for line in out.stderr.splitlines():
        if line.startswith("{"):
            extra.update(json.loads(line))
    return float(out.stdout.strip().splitlines()[-1]), extra


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--worker", choices=sorted(WORKERS))
    parser.add_argument("--algo", default="td3")
    parser.add_argument("--algos", default="td3,ddpg,sac", help="the algorithms to compare, in order")
    parser.add_argument("--threads", type=int, default=2, help="the equal-settings comparison's thread count")
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--warmup", type=int, default=1000)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--hidden", type=int, default=256)
    parser.add_argument("--num-envs", type=int, default=1)
    parser.add_argument("--compile", action="store_true")
    parser.add_argument("--precision", default="fp32", choices=["fp32", "bf16"], help="rl_cli's precision= (worker)")
    parser.add_argument("--skip-bf16", action="store_true", help="leave out precision=bf16")
    parser.add_argument("--skip-shipped", action="store_true", help="leave out the as-shipped headline")
    parser.add_argument("--skip-wide", action="store_true", help="leave out the 1024-1024 bf16 comparison")
    parser.add_argument("--only-wide", action="store_true",
                        help="only bf16 against fp32 (and SB3) at 1024-1024, batch 512 (no default sizes, memory "
                        "or scaling)")
    parser.add_argument("--wide-steps", type=int, default=400,
                        help="learning steps per measurement at 1024-1024, batch 512 (bf16 against fp32 and SB3)")
    parser.add_argument("--run-dir", default="")
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--skip-sb3", action="store_true")
    parser.add_argument("--skip-scaling", action="store_true")
    args = parser.parse_args()

    if args.worker:
        print(WORKERS[args.worker](args))
        return

    import tempfile

    if args.only_wide and (args.skip_bf16 or args.skip_wide):
        parser.error("--only-wide measures precision=bf16 at 1024-1024: it cannot go with --skip-bf16 or --skip-wide")

    if args.quick:
        args.steps, args.reps = 1000, 2
    common = {"threads": args.threads, "steps": args.steps, "warmup": args.warmup, "batch": args.batch,
              "hidden": args.hidden}
    tmp = Path(tempfile.mkdtemp(prefix="rl_cli_bench_"))
    print(f"machine: {os.cpu_count()} cores, threads={args.threads}, env={ENV_ID}, batch={args.batch}, "
          f"hidden={args.hidden}x2, 1 update/step, learning phase {args.steps} steps after {args.warmup} warm-up")
    results: dict[str, dict] = {}
    default_sizes = [] if args.only_wide else args.algos.split(",")
    for algo in [] if args.skip_shipped else default_sizes:
        results[f"{algo}_shipped"] = as_shipped(algo, common, args, tmp)
    for algo in default_sizes:
        results[algo] = compare(algo, common, args, tmp, "")
    if not args.skip_bf16 and not args.skip_wide:
        wide = {**common, "hidden": 1024, "batch": 512, "steps": args.wide_steps}
        print(f"wide: hidden 1024x2, batch 512, learning phase {args.wide_steps} steps", flush=True)
        for algo in args.algos.split(","):
            results[f"{algo}_wide"] = compare(algo, wide, args, tmp, "wide ")

    if args.only_wide:
        return
    resident, info = measure("memory")
    per = info["nbytes"] / 1e6
    naive = 1_000_000 * (2 * 348 * 4 + 17 * 4 + 4 + 1)
    print(f"replay buffer, 1M Humanoid-sized (obs 348, act 17): {per:.0f} bytes/row, {resident / 1e9:.2f} GB "
          f"resident when filled (obs and next_obs stored separately: {naive / 1e9:.2f} GB)", flush=True)

    if not args.skip_scaling:
        for label, kw in (("batch 1024", {"batch": 1024}), ("hidden 512", {"hidden": 512}),
                          ("num_envs 4", {"num_envs": 4}), ("num_envs 8", {"num_envs": 8})):
            params = {**common, "num_envs": 1, **kw}
            if "num_envs" in kw:
                params["warmup"] = max(args.warmup, 1000)
            value, _ = measure("rl_cli", algo="td3", run_dir=tmp / label.replace(" ", "_"), **params)
            print(f"scaling td3 {label}: {value:.0f} steps/s", flush=True)


if __name__ == "__main__":
    main()

"""Where a learning-phase step's CPU time goes: acting, the env step, storing, sampling and the update, one by one.

Builds a run the way rl-train does (Hopper-v5 by default, one torch thread unless --threads), fills the buffer with
--fill random-action steps, then times each part over --calls calls in CPU time (``time.process_time``, which a
busy machine inflates less than wall time), --reps times, and prints the medians in microseconds and each part's
share of their sum. The parts are timed apart, so their sum is the loop's work without its bookkeeping (logging,
eval and checkpoints are not in it).

    python benchmarks/step_parts.py                       # TD3
    python benchmarks/step_parts.py --algo sac --reps 5
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np


def cpu_us_per_call(part: Callable[[], object], calls: int) -> float:
    start = time.process_time()
    for _ in range(calls):
        part()
    return 1e6 * (time.process_time() - start) / calls


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algo", default="td3", choices=["td3", "ddpg", "sac"])
    parser.add_argument("--env", default="hopper", help="a conf/env option")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--fill", type=int, default=5000, help="random-action steps stored before timing")
    parser.add_argument("--calls", type=int, default=500)
    parser.add_argument("--reps", type=int, default=3)
    args = parser.parse_args()

    from hydra import compose, initialize_config_dir

    from rl_cli.config.paths import CONF_DIR
    from rl_cli.config.schema import register_schemas
    from rl_cli.training.build import build

    register_schemas()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose(config_name="train", overrides=[f"algo={args.algo}", f"env={args.env}",
                                                      f"threads={args.threads}", "log.progress=false"])
    components, _ = build(cfg, Path(tempfile.mkdtemp(prefix="step_parts_")))
    envs, agent, buffer = components.envs, components.agent, components.buffer
    rng = np.random.default_rng(0)
    obs, _ = envs.reset(seed=0)
    last: dict[str, np.ndarray | None] = {}

    def env_step() -> None:
        action = rng.uniform(-1.0, 1.0, size=(envs.num_envs, envs.single_action_space.shape[0])).astype(np.float32)
        next_obs, reward, terminated, truncated, info = envs.step(action)
        ended = terminated | truncated
        last.update(obs=last.get("next", obs), act=action, rew=reward, term=terminated, ended=ended,
                    final=info.get("final_obs"), next=next_obs)

    def store() -> None:
        buffer.add(last["obs"], last["act"], last["rew"], last["term"], last["ended"], last["final"])

    for _ in range(args.fill):
        env_step()
        store()
    parts: dict[str, Callable[[], object]] = {
        "explore (act + noise)": lambda: agent.explore(last["next"], 10**6),
        "env step": env_step,
        "buffer add": store,
        "buffer sample": lambda: buffer.sample(cfg.algo.batch_size),
        "update (on a sampled batch)": lambda: agent.update(buffer.sample(cfg.algo.batch_size)),
    }
    times: dict[str, list[float]] = {name: [] for name in parts}
    for _ in range(args.reps):
        for name, part in parts.items():
            times[name].append(cpu_us_per_call(part, args.calls))
    medians = {name: statistics.median(values) for name, values in times.items()}
    medians["update (on a sampled batch)"] -= medians["buffer sample"]
    total = sum(medians.values())
    print(f"{args.algo} {cfg.env.id}, {args.threads} thread(s), {args.calls} calls x {args.reps} reps, CPU us/call")
    for name, value in medians.items():
        runs = ", ".join(f"{v:.0f}" for v in times[name])
        print(f"  {name:28s} {value:8.0f}  {100 * value / total:5.1f}%   ({runs})")
    print(f"  {'sum':28s} {total:8.0f}  -> {1e6 / total:.0f} steps/s at one update per step")
    components.close()


if __name__ == "__main__":
    main()

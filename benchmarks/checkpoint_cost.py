"""Size and write time of a checkpoint with a full 1M-transition replay buffer (Hopper- and Humanoid-sized).

The write is the one the training loop does (``Checkpointer.save``: buffer file then state file, each to a temp
file, fsync, rename, then the last.pt link); training is paused for exactly that long. Median of repetitions.

    python benchmarks/checkpoint_cost.py [--reps 3] [--dir /tmp/...]
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import torch

from rl_cli.algorithms.networks import Actor, CriticEnsemble
from rl_cli.algorithms.normalizer import ObsNormalizer
from rl_cli.algorithms.td3.agent import TD3Agent
from rl_cli.replay.buffer import ReplayBuffer
from rl_cli.rundir.checkpoint import Checkpointer, load

SHAPES = {"Hopper-v5": (11, 3), "Humanoid-v5": (348, 17)}


def full_buffer(obs_dim: int, act_dim: int, capacity: int) -> ReplayBuffer:
    buffer = ReplayBuffer(capacity, obs_dim, act_dim)
    buffer.obs.normal_()
    buffer.act.uniform_(-1, 1)
    buffer.rew.normal_()
    buffer.next_row.copy_((torch.arange(capacity) + 1) % capacity)
    buffer.sampleable.fill_(True)
    buffer.size = buffer.transitions = capacity
    return buffer


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--capacity", type=int, default=1_000_000)
    parser.add_argument("--dir", default=None, help="where to write (default: a temp dir on the project's disk)")
    args = parser.parse_args()
    root = Path(args.dir or tempfile.mkdtemp(prefix="rl_cli_ckpt_", dir=Path(__file__).parent))
    try:
        for env_id, (obs_dim, act_dim) in SHAPES.items():
            buffer = full_buffer(obs_dim, act_dim, args.capacity)
            agent = TD3Agent(Actor(obs_dim, act_dim, [256, 256]), CriticEnsemble(obs_dim, act_dim, [256, 256], 2),
                             ObsNormalizer(obs_dim), gamma=0.99, tau=0.005, policy_delay=2, target_noise=0.2,
                             target_noise_clip=0.5, lr_actor=3e-4, lr_critic=3e-4)
            state = {"agent": agent.state_dict(), "counters": {"step": 0}}
            times, load_times = [], []
            for rep in range(args.reps):
                run = root / f"{env_id}_{rep}"
                ckpt = Checkpointer(run, keep=1)
                start = time.perf_counter()
                path = ckpt.save(state, step=rep, buffer_state=buffer.state_dict())
                times.append(time.perf_counter() - start)
                start = time.perf_counter()
                load(Checkpointer.buffer_path(path))
                load_times.append(time.perf_counter() - start)
                state_mb = path.stat().st_size / 1e6
                buffer_mb = Checkpointer.buffer_path(path).stat().st_size / 1e6
                shutil.rmtree(run)
            print(f"{env_id} (obs {obs_dim}, act {act_dim}), {args.capacity} transitions: buffer file "
                  f"{buffer_mb:.0f} MB + state {state_mb:.1f} MB; write (fsync'd) median "
                  f"{statistics.median(times):.2f} s (runs {', '.join(f'{t:.2f}' for t in times)}); "
                  f"buffer load median {statistics.median(load_times):.2f} s", flush=True)
            del buffer
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()

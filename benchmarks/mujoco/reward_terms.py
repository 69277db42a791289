"""What a checkpoint's evaluation return is made of, and what v4's reward function pays on the same trajectory.

The published SAC figures are on gymnasium's v4 tasks and the benchmark's cells on v5. For Hopper, Walker2d, Ant
and Humanoid, v5's reward differs from v4's (with the default arguments) in two terms only: v5 always charges the
contact cost (`info["reward_contact"]`; v4's default left it out), and v5 withholds the healthy reward on the step
that ends an episode by leaving the healthy range (v4 paid it on every step, that one included). So, on one trajectory,

    v4 return = v5 return - reward_contact summed over the episode + healthy_reward if the episode terminated.

This is v4's reward on v5's trajectory: the observation (Ant's contact forces, which the presets' cells turn off)
and, on Walker2d, the feet's friction also differ between the versions and change the trajectory itself.

For each of --episodes deterministic episodes (seeded as rl-eval seeds them) it prints the return, the sum of each
`info["reward_*"]` term, and the v4 return; then the means. An episode that terminated early is shown with the torso's
height at its end beside the task's healthy range: on Ant, for one, an episode can end by the torso rising above
1.0 m (a jump), not only by a fall.

    python benchmarks/mujoco/reward_terms.py outputs/benchmark/mujoco/sac-bhatt/ant_seed0/checkpoints/last.pt
    python benchmarks/mujoco/reward_terms.py RUN_DIR/checkpoints/step_0000150000.pt --episodes 10
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np


def v4_return(v5_return: float, terms: dict[str, float], healthy_reward: float, terminated: bool) -> float:
    """v4's reward summed over a v5 episode (see the module docstring): no contact cost, and the healthy reward
    of a terminal step paid."""
    return v5_return - terms.get("reward_contact", 0.0) + (healthy_reward if terminated else 0.0)


def torso_height(unwrapped) -> float:
    """The root body's height: qpos[2] under a free joint (Ant, Humanoid), qpos[1] for the planar walkers."""
    import mujoco

    free = unwrapped.model.njnt and unwrapped.model.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE
    return float(unwrapped.data.qpos[2 if free else 1])


class RewardTerms(gym.Wrapper):
    """Sums each step's ``info["reward_*"]`` terms over the episode and notes whether it terminated, and at
    what torso height (MuJoCo tasks)."""

    def reset(self, **kwargs):
        self.sums: dict[str, float] = {}
        self.terminated = False
        self.end_height: float | None = None
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        for key, value in info.items():
            if key.startswith("reward_"):
                self.sums[key] = self.sums.get(key, 0.0) + float(value)
        self.terminated = bool(terminated)
        if terminated and hasattr(self.env.unwrapped, "data"):
            self.end_height = torso_height(self.env.unwrapped)
        return obs, reward, terminated, truncated, info


@dataclass
class EpisodeTerms:
    seed: int
    length: int
    terminated: bool
    episode_return: float
    terms: dict[str, float]
    v4: float
    end_height: float | None = None  # the torso's height where the episode terminated
    healthy_range: tuple[float, float] | None = None

    def line(self) -> str:
        end = "terminated" if self.terminated else "time limit"
        if self.end_height is not None:
            end += f" at torso height {self.end_height:.2f}"
            if self.healthy_range is not None:
                end += f", healthy {self.healthy_range[0]:g}-{self.healthy_range[1]:g}"
        terms = ", ".join(f"{key} {value:.1f}" for key, value in self.terms.items())
        return (f"seed {self.seed}: {self.length} steps ({end}), return {self.episode_return:.1f} ({terms}); "
                f"v4's reward on this trajectory {self.v4:.1f}")


def measure(path: Path, episodes: int) -> tuple[dict, list[EpisodeTerms]]:
    from rl_cli.rundir.checkpoint import load_validated
    from rl_cli.training.build import build_policy
    from rl_cli.training.envs import make_env
    from rl_cli.training.episodes import play_episode

    state = load_validated(path)
    config = state["config"]
    env_cfg = config["env"]
    env = RewardTerms(make_env(env_cfg["id"], env_cfg.get("kwargs"), env_cfg.get("max_episode_steps")))
    agent = build_policy(config, state["agent"], env.observation_space.shape[0], env.action_space.shape[0],
                         source=path)
    healthy_reward = float(getattr(env.unwrapped, "_healthy_reward", 0.0))  # HalfCheetah has none
    healthy_range = getattr(env.unwrapped, "_healthy_z_range", None)
    first_seed = int(config["seed"]) + int(config["eval"]["seed_offset"])
    results = []
    try:
        for seed in range(first_seed, first_seed + episodes):
            total, length = play_episode(agent, env, seed)  # the episode rl-eval scores with this seed
            results.append(EpisodeTerms(seed, length, env.terminated, total, dict(env.sums),
                                        v4_return(total, env.sums, healthy_reward, env.terminated),
                                        env.end_height, tuple(healthy_range) if healthy_range else None))
    finally:
        env.close()
    return state, results


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("--episodes", type=int, default=10)
    args = parser.parse_args()
    state, results = measure(args.checkpoint, args.episodes)
    config = state["config"]
    print(f"{config['algo']['name']} {config['env']['id']} seed {config['seed']} at step "
          f"{int(state['counters']['step'])}: each evaluation episode's return, its terms, and v4's reward on it")
    for result in results:
        print("  " + result.line())
    v5 = np.mean([r.episode_return for r in results])
    v4 = np.mean([r.v4 for r in results])
    print(f"  mean return {v5:.1f}; v4's reward on the same episodes {v4:.1f} ({v4 - v5:+.1f})")
    ends = [r for r in results if r.terminated]
    if ends and ends[0].healthy_range is not None:
        above = sum(r.end_height is not None and r.end_height > ends[0].healthy_range[1] for r in ends)
        print(f"  {len(ends)} of {len(results)} episodes terminated, {above} of them with the torso above the "
              f"healthy range")
    return 0


if __name__ == "__main__":
    sys.exit(main())

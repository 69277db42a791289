"""Short real runs: every algo x noise on Pendulum leaves the contract files; same seed, same eval.csv."""

from __future__ import annotations

import math

import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from rl_cli.commands.train import train
from rl_cli.rundir.checkpoint import load

from .conftest import TINY, compose_cfg, train_cli

SCALARS = {"train/episode_return", "train/episode_length", "eval/return_mean", "eval/return_std", "loss/critic",
           "loss/actor", "q/mean", "q/target_mean", "perf/sps", "train/sigma"}
SAC_SCALARS = (SCALARS - {"train/sigma"}) | {"train/alpha", "loss/alpha", "train/entropy"}


def test_sac_smoke_run_logs_its_own_metrics(tmp_path):
    result = train(compose_cfg([*TINY, "algo=sac"]), run_dir=tmp_path)
    assert math.isfinite(result)
    header = (tmp_path / "train.csv").read_text().splitlines()[0].split(",")
    assert header == ["step", "updates", "episodes", "episode_return", "episode_length", "critic_loss", "actor_loss",
                      "q_mean", "target_q_mean", "alpha", "alpha_loss", "entropy", "threads", "sps", "time_s"]
    last = dict(zip(header, (tmp_path / "train.csv").read_text().splitlines()[-1].split(","), strict=True))
    assert 0 < float(last["alpha"]) < 1.0  # learned down from 1.0 over 200 updates
    ckpt = load(tmp_path / "checkpoints" / "last.pt")
    assert ckpt["config"]["algo"]["name"] == "sac" and ckpt["counters"]["updates"] == 200
    assert set(ckpt["agent"]) >= {"actor", "critic", "critic_target", "temperature", "alpha_opt"}
    accumulator = EventAccumulator(str(tmp_path / "tb"))
    accumulator.Reload()
    assert set(accumulator.Tags()["scalars"]) >= SAC_SCALARS


@pytest.mark.parametrize("algo", ["td3", "ddpg"])
@pytest.mark.parametrize("noise", ["gaussian", "ou", "none"])
def test_algo_noise_smoke_run_leaves_contract_files(algo, noise, tmp_path, capsys):
    cfg = compose_cfg([*TINY, f"algo={algo}", f"noise={noise}"])
    result = train(cfg, run_dir=tmp_path)
    assert math.isfinite(result)
    assert capsys.readouterr().out.strip().splitlines()[-1] == f"final eval return: {result}"
    eval_lines = (tmp_path / "eval.csv").read_text().splitlines()
    assert eval_lines[0].split(",")[:3] == ["step", "episodes", "return_mean"]
    assert [line.split(",")[0] for line in eval_lines[1:]] == ["200", "400"]
    assert float(eval_lines[-1].split(",")[2]) == result
    train_lines = (tmp_path / "train.csv").read_text().splitlines()
    assert len(train_lines) == 1 + 4
    ckpt = load(tmp_path / "checkpoints" / "last.pt")
    assert ckpt["counters"]["step"] == 400 and ckpt["counters"]["updates"] == 200
    assert ckpt["config"]["algo"]["name"] == algo
    assert set(ckpt["agent"]) >= {"actor", "critic", "actor_target", "critic_target", "actor_opt", "critic_opt",
                                  "obs_normalizer"}
    assert (tmp_path / "checkpoints" / "best.pt").exists()

    accumulator = EventAccumulator(str(tmp_path / "tb"))
    accumulator.Reload()
    tags = set(accumulator.Tags()["scalars"])
    assert tags >= SCALARS, SCALARS - tags
    evals = accumulator.Scalars("eval/return_mean")
    assert [e.step for e in evals] == [200, 400]
    assert evals[-1].value == pytest.approx(result, rel=1e-5)


def test_checkpoint_restores_the_policy(tmp_path):
    from rl_cli.training.build import build_agent

    cfg = compose_cfg(TINY)
    train(cfg, run_dir=tmp_path)
    ckpt = load(tmp_path / "checkpoints" / "last.pt")
    fresh = build_agent(cfg, 3, 1, torch.device("cpu"))
    restored = build_agent(cfg, 3, 1, torch.device("cpu"))
    restored.load_state_dict(ckpt["agent"])
    obs = torch.randn(5, 3)
    for name, tensor in ckpt["agent"]["actor"].items():
        assert torch.equal(restored.actor.state_dict()[name], tensor)
    assert not torch.equal(fresh.act(obs), restored.act(obs))  # the trained policy, not a new one
    assert restored.updates == 200 and restored.actor_opt.state_dict()["state"]


def test_same_seed_runs_write_identical_eval_csv(tmp_path):
    args = [*TINY, "total_steps=600", "seed=5", "noise=ou"]
    outputs = []
    for name in ("a", "b"):
        result = train_cli(*args, f"hydra.run.dir={tmp_path / name}")
        assert result.returncode == 0, result.stderr
        outputs.append((tmp_path / name / "eval.csv").read_bytes())
    assert outputs[0] == outputs[1]
    other = train_cli(*TINY, "total_steps=600", "seed=6", "noise=ou", f"hydra.run.dir={tmp_path / 'c'}")
    assert other.returncode == 0
    assert (tmp_path / "c" / "eval.csv").read_bytes() != outputs[0]


def test_cli_contract_run_dir_and_last_line(tmp_path):
    run_dir = tmp_path / "run"
    result = train_cli(*TINY, "env.num_envs=2", "algo.utd=0.5", f"hydra.run.dir={run_dir}")
    assert result.returncode == 0, result.stderr
    lines = result.stdout.strip().splitlines()
    assert lines[0] == f"run directory: {run_dir}"
    assert lines[-1].startswith("final eval return: ")
    float(lines[-1].removeprefix("final eval return: "))
    for name in (".hydra/config.yaml", "eval.csv", "train.csv", "checkpoints/last.pt"):
        assert (run_dir / name).is_file(), name
    assert list((run_dir / "tb").glob("events.out.tfevents.*"))
    counters = load(run_dir / "checkpoints" / "last.pt")["counters"]
    assert counters["step"] == 400
    assert counters["updates"] == (400 - 200) // 2  # utd 0.5 per collected transition


def test_obs_norm_reward_scale_grad_clip_and_sigma_decay_run(tmp_path):
    cfg = compose_cfg([*TINY, "algo.obs_norm=true", "algo.reward_scale=0.1", "algo.grad_clip_norm=1.0",
                       "noise.sigma_final=0.0", "noise.decay_steps=400"])
    train(cfg, run_dir=tmp_path)
    ckpt = load(tmp_path / "checkpoints" / "last.pt")
    assert ckpt["agent"]["obs_normalizer"]["count"].item() == 401  # reset obs + one per step
    sigma = [float(line.split(",")[9]) for line in (tmp_path / "train.csv").read_text().splitlines()[1:]]
    assert sigma == pytest.approx([0.075, 0.05, 0.025, 0.0])

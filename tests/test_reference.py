"""TD3 and DDPG after the agent-interface redesign against runs recorded before it (tests/reference/README.md):
the same bytes in eval.csv, the same losses in train.csv, and old checkpoints that still resume and evaluate."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from .conftest import eval_cli, train_cli

REFERENCE = Path(__file__).parent / "reference"
NOISE = {"td3": "gaussian", "ddpg": "ou"}


def command(algo: str, run: Path, *extra: str) -> list[str]:
    return [f"algo={algo}", "env=pendulum", f"noise={NOISE[algo]}", "seed=0", "total_steps=600",
            "learning_starts=200", "algo.batch_size=64", "eval.every=200", "eval.episodes=2", "log.every=100",
            "checkpoint.every=300", "checkpoint.keep=2", "log.progress=false", "threads=1",
            "network.hidden_sizes=[32,32]", f"hydra.run.dir={run}", *extra]


def losses(path: Path) -> list[list[str]]:
    """train.csv without its wall-clock columns (sps, time_s)."""
    return [line.split(",")[:-2] for line in path.read_text().splitlines()]


@pytest.mark.parametrize("algo", ["td3", "ddpg"])
def test_same_eval_bytes_and_losses_as_before_the_redesign(algo, tmp_path):
    result = train_cli(*command(algo, tmp_path / "run"))
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "run" / "eval.csv").read_bytes() == (REFERENCE / algo / "eval.csv").read_bytes()
    assert losses(tmp_path / "run" / "train.csv") == losses(REFERENCE / algo / "train.csv")


@pytest.mark.parametrize("algo", ["td3", "ddpg"])
def test_a_checkpoint_from_before_the_redesign_resumes_and_evaluates(algo, tmp_path):
    old = tmp_path / "old"
    (old / "checkpoints").mkdir(parents=True)
    for name in ("step_0000000300.pt", "step_0000000300.buffer.pt"):
        shutil.copyfile(REFERENCE / algo / name, old / "checkpoints" / name)
    result = train_cli(*command(algo, tmp_path / "new", f"resume={old / 'checkpoints' / 'step_0000000300.pt'}"))
    assert result.returncode == 0, result.stderr
    rows = (tmp_path / "new" / "eval.csv").read_text().splitlines()
    assert rows[-2:] == (REFERENCE / algo / "eval.csv").read_text().splitlines()[-2:]  # steps 400 and 600
    scored = eval_cli(f"checkpoint={old / 'checkpoints' / 'step_0000000300.pt'}", "episodes=2",
                      f"out={tmp_path / 'score.json'}")
    assert scored.returncode == 0, scored.stderr
    report = json.loads((tmp_path / "score.json").read_text())
    assert report["step"] == 300 and report["algo"] == algo and len(report["returns"]) == 2

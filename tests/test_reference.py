"""TD3 and DDPG against recorded reference runs (tests/reference/README.md): the same bytes in eval.csv, the same
losses in train.csv, the recorded step-300 checkpoint resuming to the same end, and checkpoints written before the
agent redesign still loading, resuming and evaluating."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import pytest

from .conftest import eval_cli, run_cli, train_cli

REFERENCE = Path(__file__).parent / "reference"
NOISE = {"td3": "gaussian", "ddpg": "ou"}


def command(algo: str, run: Path, *extra: str) -> list[str]:
    return [f"algo={algo}", "env=pendulum", f"noise={NOISE[algo]}", "seed=0", "total_steps=600",
            "learning_starts=200", "algo.batch_size=64", "eval.every=200", "eval.episodes=2", "log.every=100",
            "checkpoint.every=300", "checkpoint.keep=2", "log.progress=false", "threads=1",
            "network.hidden_sizes=[32,32]", f"hydra.run.dir={run}", *extra]


def losses(path: Path) -> list[dict[str, str]]:
    """train.csv without the columns that differ between equal runs (thread count, wall-clock timings)."""
    with open(path, newline="") as handle:
        return [{k: v for k, v in row.items() if k not in ("threads", "sps", "time_s")}
                for row in csv.DictReader(handle)]


@pytest.mark.parametrize("algo", ["td3", "ddpg"])
def test_same_eval_bytes_and_losses_as_before_the_redesign(algo, tmp_path):
    result = train_cli(*command(algo, tmp_path / "run"))
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "run" / "eval.csv").read_bytes() == (REFERENCE / algo / "eval.csv").read_bytes()
    assert losses(tmp_path / "run" / "train.csv") == losses(REFERENCE / algo / "train.csv")


def resume_from(algo: str, folder: Path, tmp_path: Path, name: str) -> tuple[list[str], Path]:
    """Continue the step-300 checkpoint kept in ``folder`` to step 600; (eval.csv lines, the copied checkpoint)."""
    old = tmp_path / f"{name}_ckpt"
    (old / "checkpoints").mkdir(parents=True)
    for file in ("step_0000000300.pt", "step_0000000300.buffer.pt"):
        shutil.copyfile(folder / file, old / "checkpoints" / file)
    checkpoint = old / "checkpoints" / "step_0000000300.pt"
    result = train_cli(*command(algo, tmp_path / name, f"resume={checkpoint}"))
    assert result.returncode == 0, result.stderr
    return (tmp_path / name / "eval.csv").read_text().splitlines(), checkpoint


@pytest.mark.parametrize("algo", ["td3", "ddpg"])
def test_the_recorded_checkpoint_resumes_to_the_recorded_end(algo, tmp_path):
    rows, _ = resume_from(algo, REFERENCE / algo, tmp_path, "new")
    assert rows[-2:] == (REFERENCE / algo / "eval.csv").read_text().splitlines()[-2:]  # steps 400 and 600


@pytest.mark.parametrize("algo", ["td3", "ddpg"])
def test_a_checkpoint_from_before_the_redesign_resumes_and_evaluates(algo, tmp_path):
    """Written by ef56e1f's code (its numbers predate MKL_CBWR, so only the format is checked: it loads, the run
    continues to step 600 with evaluations at 400 and 600, and rl-eval scores it)."""
    rows, checkpoint = resume_from(algo, REFERENCE / algo / "pre_redesign", tmp_path, "old")
    assert [row.split(",")[0] for row in rows[-2:]] == ["400", "600"]
    scored = eval_cli(f"checkpoint={checkpoint}", "episodes=2", f"out={tmp_path / 'score.json'}")
    assert scored.returncode == 0, scored.stderr
    report = json.loads((tmp_path / "score.json").read_text())
    assert report["step"] == 300 and report["algo"] == algo and len(report["returns"]) == 2


@pytest.mark.parametrize("algo", ["td3", "ddpg"])
def test_without_rl_clis_thread_defaults_the_first_recording_is_reproduced(algo, tmp_path, monkeypatch):
    """RL_CLI_THREAD_DEFAULTS=0 (no MKL_CBWR) at one thread gives the numbers of the code before it, byte for byte:
    the way to reproduce records made before (the MuJoCo benchmark's TD3/DDPG runs among them)."""
    monkeypatch.delenv("MKL_CBWR", raising=False)  # this process's import of rl_cli set it; the child must not get it
    result = run_cli(command(algo, tmp_path / "run"), cwd=tmp_path, env={"RL_CLI_THREAD_DEFAULTS": "0"})
    assert result.returncode == 0, result.stderr[-2000:]
    first = (REFERENCE / algo / "pre_redesign" / "eval.csv").read_bytes()
    assert (tmp_path / "run" / "eval.csv").read_bytes() == first
    assert first != (REFERENCE / algo / "eval.csv").read_bytes()  # MKL_CBWR did change the numbers

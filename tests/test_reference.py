"""TD3 and DDPG against recorded reference runs (tests/reference/README.md): the same bytes in eval.csv, the same
losses in train.csv, the recorded step-300 checkpoint resuming to the same end, and checkpoints written before the
agent redesign still loading, resuming and evaluating.

A run's last bits depend on the CPU (MKL and torch pick AVX2 or AVX-512 kernels, and MKL's strict mode is
reproducible only within one code path), so the recordings are kept per CPU kind (``cpu_kind()``); on a kind with
no recording the byte-for-byte cases skip and say how to record one:

    .venv/bin/python -m tests.test_reference --record
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import pytest
import torch

from rl_cli.training.threads import cpu_kind

from .conftest import RL_TRAIN, eval_cli, train_cli

REFERENCE = Path(__file__).parent / "reference"
PRE_REDESIGN = REFERENCE / "pre_redesign"  # ef56e1f's step-300 checkpoints and its eval.csv
FIRST_RECORDING_CPU = "GenuineIntel-AVX512"  # where ef56e1f's numbers were recorded
NOISE = {"td3": "gaussian", "ddpg": "ou"}
RECORDED_FILES = ("eval.csv", "train.csv", "step_0000000300.pt", "step_0000000300.buffer.pt")
WITHOUT_DEFAULTS = "without_thread_defaults"  # <kind>/<this>/<algo>/eval.csv: RL_CLI_THREAD_DEFAULTS=0's numbers


def recorded(algo: str) -> Path:
    """This CPU kind's recording of ``algo``, or a skip that says how to make one."""
    folder = REFERENCE / cpu_kind() / algo
    if not (folder / "eval.csv").exists():
        recorded_kinds = sorted(d.name for d in REFERENCE.iterdir() if d.is_dir() and d != PRE_REDESIGN)
        pytest.skip(f"no reference run recorded for this CPU kind ({cpu_kind()}; recorded: "
                    f"{', '.join(recorded_kinds)}): python -m tests.test_reference --record")
    return folder


def on_first_recording_cpu() -> bool:
    """Whether this CPU takes the kernels the first recording was made with. Without MKL's strict mode MKL picks
    kernels per CPU generation, not per ``cpu_kind()``: an AVX-512 Xeon without AMX (model 85, 2026-12-18) gave
    TD3 other bits than the AMX machine (DDPG the same), while the strict-mode recordings matched there."""
    return cpu_kind() == FIRST_RECORDING_CPU and torch.cpu._is_amx_tile_supported()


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
def test_same_eval_bytes_and_losses_as_recorded(algo, tmp_path):
    folder = recorded(algo)
    result = train_cli(*command(algo, tmp_path / "run"))
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "run" / "eval.csv").read_bytes() == (folder / "eval.csv").read_bytes()
    assert losses(tmp_path / "run" / "train.csv") == losses(folder / "train.csv")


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
    folder = recorded(algo)
    rows, _ = resume_from(algo, folder, tmp_path, "new")
    assert rows[-2:] == (folder / "eval.csv").read_text().splitlines()[-2:]  # steps 400 and 600


@pytest.mark.parametrize("algo", ["td3", "ddpg"])
def test_a_checkpoint_from_before_the_redesign_resumes_and_evaluates(algo, tmp_path):
    """Written by ef56e1f's code (its numbers predate MKL_CBWR, so only the format is checked: it loads, the run
    continues to step 600 with evaluations at 400 and 600, and rl-eval scores it)."""
    rows, checkpoint = resume_from(algo, PRE_REDESIGN / algo, tmp_path, "old")
    assert [row.split(",")[0] for row in rows[-2:]] == ["400", "600"]
    scored = eval_cli(f"checkpoint={checkpoint}", "episodes=2", f"out={tmp_path / 'score.json'}")
    assert scored.returncode == 0, scored.stderr
    report = json.loads((tmp_path / "score.json").read_text())
    assert report["step"] == 300 and report["algo"] == algo and len(report["returns"]) == 2


def without_defaults(algo: str, run: Path) -> subprocess.CompletedProcess:
    """The reference command with RL_CLI_THREAD_DEFAULTS=0 and no MKL_CBWR (this process's import of rl_cli set
    it; the child must not get it)."""
    env = {k: v for k, v in os.environ.items() if k not in ("MKL_CBWR", "HYDRA_FULL_ERROR")}
    return subprocess.run([str(RL_TRAIN), *command(algo, run)], cwd=run.parent, capture_output=True, text=True,
                          timeout=600, env={**env, "RL_CLI_THREAD_DEFAULTS": "0"})


# DDPG's case in make test only: test-fast keeps TD3's (the switch is the same for both)
@pytest.mark.parametrize("algo", ["td3", pytest.param("ddpg", marks=pytest.mark.slow)])
def test_without_rl_clis_thread_defaults_the_recorded_numbers_are_reproduced(algo, tmp_path):
    """RL_CLI_THREAD_DEFAULTS=0 (no MKL_CBWR) at one thread is how records made before MKL_CBWR (the MuJoCo
    benchmark's first TD3/DDPG runs) are reproduced, on the CPU kind they were made on: there (the AMX machine) it
    gives the first recording, ef56e1f's eval.csv, byte for byte. On every other kind it must give that kind's own
    recording of the same path (``--record-without-defaults``), so the path is held still everywhere; either way
    the numbers differ from the MKL_CBWR recording, so the switch really is off."""
    if on_first_recording_cpu():
        expected = PRE_REDESIGN / algo / "eval.csv"
    else:
        expected = REFERENCE / cpu_kind() / WITHOUT_DEFAULTS / algo / "eval.csv"
        if not expected.exists():
            pytest.skip(f"no recording without rl_cli's thread defaults for this CPU kind ({cpu_kind()}): "
                        "python -m tests.test_reference --record-without-defaults")
    (tmp_path / "run").mkdir()
    result = without_defaults(algo, tmp_path / "run")
    assert result.returncode == 0, result.stderr[-2000:]
    assert (tmp_path / "run" / "eval.csv").read_bytes() == expected.read_bytes()
    strict = REFERENCE / (FIRST_RECORDING_CPU if on_first_recording_cpu() else cpu_kind()) / algo / "eval.csv"
    if strict.exists():
        assert expected.read_bytes() != strict.read_bytes()  # MKL_CBWR changes them


def record(force: bool = False) -> Path:
    """Run the reference command for TD3 and DDPG and keep its files as this CPU kind's recording."""
    target = REFERENCE / cpu_kind()
    if target.exists() and not force:
        raise SystemExit(f"{target} exists: a recording is made once, on purpose (--force replaces it)")
    with tempfile.TemporaryDirectory() as scratch:
        for algo in NOISE:
            run = Path(scratch) / algo
            result = train_cli(*command(algo, run))
            if result.returncode != 0:
                raise SystemExit(result.stderr)
            (target / algo).mkdir(parents=True, exist_ok=True)
            for name in RECORDED_FILES:
                source = run / name if name.endswith(".csv") else run / "checkpoints" / name
                shutil.copyfile(source, target / algo / name)
    return target


def record_without_defaults(force: bool = False) -> Path:
    """This CPU kind's eval.csv of the reference command with RL_CLI_THREAD_DEFAULTS=0, for TD3 and DDPG."""
    target = REFERENCE / cpu_kind() / WITHOUT_DEFAULTS
    if target.exists() and not force:
        raise SystemExit(f"{target} exists: a recording is made once, on purpose (--force replaces it)")
    with tempfile.TemporaryDirectory() as scratch:
        for algo in NOISE:
            run = Path(scratch) / algo
            run.mkdir()
            result = without_defaults(algo, run)
            if result.returncode != 0:
                raise SystemExit(result.stderr)
            (target / algo).mkdir(parents=True, exist_ok=True)
            shutil.copyfile(run / "eval.csv", target / algo / "eval.csv")
    return target


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description="Record this CPU kind's reference runs (tests/reference/).")
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument("--record", action="store_true", help="the runs with rl_cli's defaults (MKL_CBWR)")
    what.add_argument("--record-without-defaults", action="store_true", help="RL_CLI_THREAD_DEFAULTS=0's eval.csv")
    parser.add_argument("--force", action="store_true", help="replace an existing recording")
    args = parser.parse_args()
    made = record(args.force) if args.record else record_without_defaults(args.force)
    print(f"recorded {made}")

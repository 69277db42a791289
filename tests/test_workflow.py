"""A quiet console (MuJoCo's asset deprecation dropped, real warnings kept), a start that loads only what the run
uses, and sweep job directories named by the swept keys only, so that re-running a sweep with resume=auto continues
each job in its own directory."""

from __future__ import annotations

import csv
import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from omegaconf import OmegaConf

from rl_cli.config.schema import job_name_overrides

from .conftest import TINY, train_cli

# Two HalfCheetah envs as rl-train makes them (the vectorised training env and the eval env), then one real
# MuJoCo warning: a NaN position makes MuJoCo warn that the simulation is unstable.
HALFCHEETAH_AND_A_REAL_WARNING = """
import numpy as np
from rl_cli.training.envs import make_env, make_vector_env
envs = make_vector_env("HalfCheetah-v5", 1)
env = make_env("HalfCheetah-v5")
env.reset(seed=0)
env.unwrapped.data.qpos[0] = np.nan
env.step(np.zeros(env.action_space.shape, dtype=np.float32))
print("done", flush=True)
"""


def test_halfcheetah_is_quiet_but_real_mujoco_warnings_still_show(tmp_path):
    # a fresh interpreter: MuJoCo's C library writes to the process's stderr (and MUJOCO_LOG.TXT) by itself
    result = subprocess.run([sys.executable, "-W", "ignore", "-c", HALFCHEETAH_AND_A_REAL_WARNING], cwd=tmp_path,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0 and result.stdout.strip() == "done", result.stderr
    assert "settotalmass" not in result.stdout + result.stderr
    lines = [line for line in result.stderr.splitlines() if "MuJoCo" in line]
    assert len(lines) == 1 and lines[0].startswith("warning: MuJoCo: Nan, Inf or huge value in QPOS"), result.stderr
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()


def test_without_rl_cli_mujoco_prints_it_itself(tmp_path):
    """The check above can fail: plain gymnasium prints the deprecation once per env it makes."""
    code = "import gymnasium as gym; gym.make('HalfCheetah-v5'); gym.make('HalfCheetah-v5')"
    result = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert (result.stdout + result.stderr).count("settotalmass") == 2


# what a Pendulum run's start loads: its env and TensorBoard writer, then whether boto3 still imports for whoever
# needs it later (a tracker's S3 artifact store)
PENDULUM_START = """
import sys
from rl_cli.rundir.logs import SummaryWriter
from rl_cli.training.envs import make_env
make_env("Pendulum-v1").reset(seed=0)
writer = SummaryWriter("tb")
writer.add_scalar("x", 1.0, 0)
writer.close()
print(sorted(name for name in ("mujoco", "boto3", "botocore") if name in sys.modules))
try:
    import boto3
    print("boto3 imports")
except ImportError:
    print("no boto3")
"""


def test_a_pendulum_run_starts_without_mujoco_or_the_s3_client(tmp_path):
    """Neither MuJoCo (for a task that is not one of its) nor tensorboard's S3 client (boto3, 0.3-0.5 s where it is
    installed) is imported for a local classic-control run; the events are written, and boto3 is left importable."""
    result = subprocess.run([sys.executable, "-c", PENDULUM_START], cwd=tmp_path, capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr
    loaded, boto3 = result.stdout.splitlines()
    assert loaded == "[]"
    assert boto3 == ("boto3 imports" if importlib.util.find_spec("boto3") else "no boto3")
    assert list((tmp_path / "tb").glob("events.out.tfevents.*"))


def _root(tmp_path: Path, task: list[str], command_line: list[str] | None, params: dict | None = None):
    """The part of a job's config the job_dirname resolver reads; multirun.yaml is what Hydra's sweeper saves."""
    sweep = tmp_path / "sweep"
    sweep.mkdir(parents=True, exist_ok=True)
    if command_line is not None:
        (sweep / "multirun.yaml").write_text(yaml.safe_dump({"hydra": {"overrides": {"task": command_line}}}))
    return OmegaConf.create({"hydra": {"sweep": {"dir": str(sweep)}, "overrides": {"task": task},
                                       "sweeper": {"params": params}}})


def test_job_names_hold_the_swept_keys_only(tmp_path):
    command_line = ["algo=td3,ddpg", "seed=range(2)", "env=pendulum", "total_steps=400", "resume=auto",
                    "threads=1,2", "log.every=100", "checkpoint.every=200,400", "logger=wandb,mlflow"]
    task = ["algo=ddpg", "seed=1", "env=pendulum", "total_steps=400", "resume=auto", "threads=2", "log.every=100",
            "checkpoint.every=400", "logger=mlflow"]
    # swept: algo, seed (threads, checkpoint.* and logger are swept too, but change nothing a job computes)
    assert job_name_overrides(_root(tmp_path, task, command_line)) == ["algo=ddpg", "seed=1"]
    # the same job with resume=auto added, as when the sweep is run again to continue: the same name
    again = [o for o in command_line if o != "resume=auto"]
    assert job_name_overrides(_root(tmp_path, task, again)) == ["algo=ddpg", "seed=1"]
    # Optuna: the search space (the sweeper's params) is what is swept
    optuna = _root(tmp_path / "o", ["algo.tau=0.01", "env=hopper", "+env.kwargs.x=1"], None,
                   params={"algo.tau": "tag(log, interval(0.001, 0.1))"})
    assert job_name_overrides(optuna) == ["algo.tau=0.01"]
    # nothing known to be swept (another sweeper): every override that changes what the job computes
    unknown = _root(tmp_path / "u", ["seed=3", "resume=auto", "network.hidden_sizes=[64,64]"], None)
    assert job_name_overrides(unknown) == ["network.hidden_sizes=[64,64]", "seed=3"]


@pytest.mark.slow
def test_rerunning_a_sweep_with_resume_auto_continues_each_job_in_its_directory(tmp_path):
    sweep = tmp_path / "sweep"
    args = ["-m", "algo=td3,ddpg", "seed=0", *TINY, f"hydra.sweep.dir={sweep}"]
    first = train_cli(*args)
    assert first.returncode == 0, first.stderr[-2000:]
    names = sorted(p.name for p in sweep.iterdir() if p.is_dir())
    assert names == ["0_algo=td3", "1_algo=ddpg"]
    finals = {row["dir"]: row["final_return"] for row in _index(sweep)}
    before = {name: _files(sweep / name) for name in names}
    # the same command again without resume=auto: each job is refused, and the runs there stay finished runs
    refused = train_cli(*args)
    assert refused.returncode == 1
    assert f"sweep: 2 jobs: 2 refused; index: {sweep / 'index.csv'}" in refused.stdout, refused.stdout[-2000:]
    assert {row["dir"]: (row["status"], row["final_return"]) for row in _index(sweep)} == \
        {name: ("refused", final) for name, final in finals.items()}
    for name in names:
        assert _files(sweep / name) == {**before[name], "refused.txt": (sweep / name / "refused.txt").read_bytes()}
    # again, to continue: resume=auto, a longer run, other threads and logging
    again = train_cli(*[a for a in args if not a.startswith(("total_steps=", "threads=", "log.every="))],
                      "resume=auto", "total_steps=600", "threads=2", "log.every=200")
    assert again.returncode == 0, again.stderr[-2000:]
    assert sorted(p.name for p in sweep.iterdir() if p.is_dir()) == names
    for name in names:
        assert f"resuming from {sweep / name / 'checkpoints' / 'step_0000000400.pt'} at step 400" in again.stdout
        with open(sweep / name / "eval.csv", newline="") as handle:
            assert [row["step"] for row in csv.DictReader(handle)] == ["200", "400", "600"]
    with open(sweep / "index.csv", newline="") as handle:
        index = list(csv.DictReader(handle))
    assert [row["dir"] for row in index] == names  # the full overrides stay in the index
    assert all("resume=auto" in row["overrides"] and "total_steps=600" in row["overrides"] for row in index)
    assert "sweep: 2 jobs: 2 finished" in again.stdout and not list(sweep.glob("*/refused.txt"))
    # a further sweep into the same directory sums up its own job only; the index lists all three
    more = train_cli("-m", "algo=sac", "seed=0", *TINY, f"hydra.sweep.dir={sweep}")
    assert more.returncode == 0, more.stderr[-2000:]
    assert f"sweep: 1 jobs: 1 finished; index: {sweep / 'index.csv'}" in more.stdout, more.stdout[-2000:]
    assert len(_index(sweep)) == 3


def _index(sweep: Path) -> list[dict[str, str]]:
    with open(sweep / "index.csv", newline="") as handle:
        return list(csv.DictReader(handle))


def _files(run: Path) -> dict[str, bytes]:
    """A job directory's files and their bytes (its lock aside)."""
    return {str(p.relative_to(run)): p.read_bytes() for p in sorted(run.rglob("*"))
            if p.is_file() and p.name != ".rl_cli.lock"}

"""Multirun for real: joblib (parallel, thread share, index), submitit (preempt, requeue, resume), Ray on loopback,
Optuna search, TensorBoard HParams, and rl-report over a real sweep."""

from __future__ import annotations

import csv
import itertools
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from tensorboard.backend.event_processing.event_file_loader import EventFileLoader
from tensorboard.plugins.hparams import plugin_data_pb2

from rl_cli.analysis.run_reader import read_run
from rl_cli.config.paths import CONF_DIR
from rl_cli.config.schema import JOB_DIRNAME_MAX, job_dirname
from rl_cli.sweeps.launchers import threads_for_job

from .conftest import RL_TRAIN, TINY, algo_options, report_cli, run_cli

# the launcher and sweeper plugins against real processes (tens of seconds each): in make test, not make test-fast
HEAVY = pytest.mark.slow

SWEEP_TINY = [o for o in TINY if not o.startswith("threads=")]  # the launcher decides the threads
BIN = Path(sys.executable).parent


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def _sweep_dir(root: Path) -> Path:
    (sweep,) = (root / "outputs" / "multirun").iterdir()
    return sweep


def _job_dirs(sweep: Path) -> list[Path]:
    return sorted((p for p in sweep.iterdir() if p.is_dir() and (p / "eval.csv").exists()),
                  key=lambda p: int(p.name.split("_", 1)[0]))


def assert_failed_jobs_recorded(sweep: Path, result: subprocess.CompletedProcess, failed: dict[str, str],
                                finished: int) -> list[dict[str, str]]:
    """The sweep ran every job, exited 1, summed up, and index.csv names each failed job, its error and its log."""
    assert result.returncode == 1, result.stderr[-3000:]
    index = _rows(sweep / "index.csv")
    by_status = {status: [row for row in index if row["status"] == status] for status in ("failed", "finished")}
    assert len(by_status["finished"]) == finished, index
    assert {row["job"]: row["error"] for row in by_status["failed"]}.keys() == failed.keys(), index
    for row in by_status["failed"]:
        assert row["error"].startswith("error: ") and failed[row["job"]] in row["error"], row
        log = (sweep / row["log"]).read_text()
        assert log.splitlines()[0] == row["error"] and "Traceback" in log  # details kept in the file
    output = result.stdout + result.stderr
    assert f"sweep: {len(index)} jobs: {len(failed)} failed, {finished} finished; index: {sweep / 'index.csv'}" \
        in output, output[-3000:]
    assert "Traceback" not in output and "Error executing job" not in output
    return index


@pytest.fixture(scope="module")
def joblib_sweep(tmp_path_factory) -> tuple[Path, subprocess.CompletedProcess]:
    root = tmp_path_factory.mktemp("joblib")
    # seed=-1 fails in two of the six jobs: the other four must still run, in parallel
    result = run_cli(["-m", "hydra/launcher=parallel", "hydra.launcher.n_jobs=2", "algo=td3,ddpg", "seed=0,1,-1",
                      *SWEEP_TINY], cwd=root)
    return _sweep_dir(root), result


@HEAVY
def test_joblib_sweep_records_failed_jobs_and_runs_the_rest(joblib_sweep):
    sweep, result = joblib_sweep
    assert_failed_jobs_recorded(sweep, result, {"2": "seed=-1 is not allowed", "5": "seed=-1 is not allowed"}, 4)


@HEAVY
def test_joblib_sweep_gives_readable_run_dirs_and_an_index(joblib_sweep):
    sweep, _ = joblib_sweep
    jobs = _job_dirs(sweep)
    assert len(jobs) == 4
    index = [row for row in _rows(sweep / "index.csv") if row["status"] != "failed"]
    assert [row["job"] for row in index] == ["0", "1", "3", "4"]
    combos = set()
    for row, job in zip(index, jobs, strict=True):
        overrides = row["overrides"].split()
        combos.add(tuple(o for o in overrides if o.startswith(("algo=", "seed="))))
        assert row["dir"] == job.name and row["status"] == "finished"
        for needed in (".hydra/config.yaml", "train.csv", "checkpoints/last.pt", "tb"):
            assert (job / needed).exists(), (job, needed)
        assert float(row["final_return"]) == read_run(job).final_return
        # the job dir names its overrides
        assert overrides[0].replace("/", "~") in job.name
    assert combos == {(f"algo={a}", f"seed={s}") for a in ("td3", "ddpg") for s in (0, 1)}


@HEAVY
def test_joblib_jobs_run_in_parallel_and_share_the_cores(joblib_sweep):
    sweep, result = joblib_sweep
    share = max(1, (os.cpu_count() or 1) // 2)
    assert result.stdout.count(f"torch threads: {share} (") == 4, result.stdout[-2000:]
    # two jobs ran at once: some pair's run intervals overlap (not necessarily jobs 0 and 1: on a loaded machine
    # the second worker can still be importing torch when the 2-second job 0 ends, as it did under CI on 2 cores)
    spans = [((job / ".hydra" / "config.yaml").stat().st_mtime, (job / "checkpoints" / "last.pt").stat().st_mtime)
             for job in _job_dirs(sweep)]
    assert any(a[0] < b[1] and b[0] < a[1] for a, b in itertools.combinations(spans, 2)), spans


def _hparams_events(tb_dir: Path) -> tuple[dict[str, object], list[str]]:
    values, metrics = {}, []
    for events in tb_dir.glob("events.out.tfevents.*"):
        for event in EventFileLoader(str(events)).Load():
            for value in event.summary.value:
                if value.metadata.plugin_data.plugin_name != "hparams":
                    continue
                data = plugin_data_pb2.HParamsPluginData.FromString(value.metadata.plugin_data.content)
                if data.HasField("session_start_info"):
                    for key, hp in data.session_start_info.hparams.items():
                        kind = hp.WhichOneof("kind")
                        values[key] = getattr(hp, kind)
                if data.HasField("experiment"):
                    metrics = [m.name.tag for m in data.experiment.metric_infos]
    return values, metrics


# the hparams and rl-report checks over the joblib sweep are make test only (its 13 s fixture): make test-fast
# checks both over the sequential sweep of the three algorithms below
@HEAVY
def test_each_run_logs_its_hyperparameters_for_the_hparams_tab(joblib_sweep):
    sweep, _ = joblib_sweep
    for job in _job_dirs(sweep):
        config = yaml.safe_load((job / ".hydra" / "config.yaml").read_text())
        values, metrics = _hparams_events(job / "tb")
        assert values["algo.name"] == config["algo"]["name"]
        assert values["seed"] == config["seed"]
        assert values["algo.lr_actor"] == pytest.approx(config["algo"]["lr_actor"])
        assert values["algo.n_critics"] == config["algo"]["n_critics"]
        assert "hparams/final_return" in metrics


@HEAVY
def test_rl_report_over_the_sweep(joblib_sweep, tmp_path):
    sweep, _ = joblib_sweep
    out = tmp_path / "report"
    result = subprocess.run([str(BIN / "rl-report"), str(sweep), "--out", str(out)], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    rows = {row["variant"]: row for row in _rows(out / "report.csv")}
    assert set(rows) == {"td3", "ddpg"}
    finals = {"td3": [], "ddpg": []}
    for job in _job_dirs(sweep):
        run = read_run(job)
        finals[run.algo].append(run.final_return)
    for algo, values in finals.items():
        assert int(rows[algo]["seeds"]) == 2 and rows[algo]["env"] == "Pendulum-v1"
        assert float(rows[algo]["mean"]) == pytest.approx(np.mean(values))
        assert float(rows[algo]["ci_low"]) <= float(rows[algo]["mean"]) <= float(rows[algo]["ci_high"])
    import matplotlib.image  # here, not at collection (0.3-0.5 s per worker)

    image = matplotlib.image.imread(out / "curves.png")
    assert image.ndim == 3 and image.shape[0] > 100 and np.ptp(image[..., :3]) > 0.5
    assert "| Pendulum-v1 | td3 | 2 |" in (out / "report.md").read_text()


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@HEAVY
def test_ray_launcher_against_a_local_ray_cluster_on_loopback(tmp_path, joblib_sweep):
    # Ray runs its workers at nice 15: on a busy machine they crawl (4 steps/s instead of 100); keep them at 0
    env = {**os.environ, "RAY_AUTH_MODE": "disabled", "RAY_USAGE_STATS_ENABLED": "0", "RAY_worker_niceness": "0"}
    env.pop("HYDRA_FULL_ERROR", None)
    port = _free_port()
    ray = str(BIN / "ray")
    start = subprocess.run([ray, "start", "--head", "--node-ip-address=127.0.0.1", f"--port={port}", "--num-cpus=2",
                            "--include-dashboard=false", "--disable-usage-stats"], capture_output=True, text=True,
                           env=env, timeout=180)
    assert start.returncode == 0, start.stderr[-2000:]
    try:
        # Ray workers run in the cluster's own working directory: a sweep dir they all see must be absolute
        result = subprocess.run([str(RL_TRAIN), "-m", "hydra/launcher=ray_cluster",
                                 f"hydra.launcher.ray.init.address=127.0.0.1:{port}",
                                 f"hydra.sweep.dir={tmp_path / 'sweep'}", "algo=td3", "seed=0,1",
                                 "algo.tau=0.005,1.5", *SWEEP_TINY],
                                cwd=tmp_path, capture_output=True, text=True, env=env, timeout=300)
    finally:
        subprocess.run([ray, "stop", "--force"], capture_output=True, env=env, timeout=120)
    assert "Connected to Ray cluster" in result.stderr
    assert_failed_jobs_recorded(tmp_path / "sweep", result, {"1": "algo.tau=1.5", "3": "algo.tau=1.5"}, 2)
    jobs = _job_dirs(tmp_path / "sweep")
    assert len(jobs) == 2
    # the same seed and thread count give the same run whichever launcher ran it
    joblib_runs = {(r.algo, r.seed): r for r in map(read_run, _job_dirs(joblib_sweep[0]))}
    for job in jobs:
        run = read_run(job)
        assert run.eval_returns == joblib_runs[("td3", run.seed)].eval_returns


@HEAVY
def test_submitit_local_requeues_a_preempted_job_which_resumes(tmp_path):
    args = ["-m", "hydra/launcher=submitit", "resume=auto", "env=pendulum", "algo.gamma=0.99,1.5", "total_steps=3000",
            "learning_starts=200", "algo.batch_size=64", "eval.every=1000", "eval.episodes=2", "log.every=500",
            "checkpoint.every=1000", "log.progress=false"]
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    launcher = subprocess.Popen([str(RL_TRAIN), *args], cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 300  # only guards against a hang: 1000 Pendulum steps can take 2 min under load
        while not list(tmp_path.glob("outputs/multirun/*/*/checkpoints/last.pt")):
            assert time.monotonic() < deadline and launcher.poll() is None, "no checkpoint appeared"
            time.sleep(0.2)
        # what SLURM does before a preemption or the time limit: USR2 to the job's process
        jobs = subprocess.run(["pgrep", "-f", "submitit.core._submit"], capture_output=True, text=True).stdout.split()
        assert jobs, "the submitit job process was not found"
        for pid in jobs:
            os.kill(int(pid), signal.SIGUSR2)
        output, _ = launcher.communicate(timeout=240)
    finally:
        if launcher.poll() is None:
            launcher.kill()
    sweep = _sweep_dir(tmp_path)
    completed = subprocess.CompletedProcess(args, launcher.returncode, output, "")
    assert_failed_jobs_recorded(sweep, completed, {"1": "algo.gamma=1.5 is not allowed"}, 1)
    (job,) = _job_dirs(sweep)
    log = "".join(p.read_text() for p in sweep.glob(".submitit/*/*_log.*"))
    assert "this job is preempted" in log and "Requeued job" in log, log[-3000:]
    assert "resuming from" in log and "final eval return:" in log
    run = read_run(job)
    assert run.eval_steps == [1000, 2000, 3000] and run.status == "finished"


@HEAVY
def test_optuna_search_maximises_the_returned_eval_return(tmp_path):
    tiny = [o for o in TINY if not o.startswith(("algo.batch_size", "learning_starts", "total_steps", "eval.every",
                                                  "checkpoint.every"))]
    result = run_cli(["-m", "hparams_search=td3_optuna", "hydra.sweeper.n_trials=3", "total_steps=700",
                      "learning_starts=512", "eval.every=700", "checkpoint.every=700", *tiny], cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    sweep = _sweep_dir(tmp_path)
    runs = [read_run(job) for job in _job_dirs(sweep)]
    assert len(runs) == 3
    best = yaml.safe_load((sweep / "optimization_results.yaml").read_text())
    assert best["best_value"] == pytest.approx(max(r.final_return for r in runs))
    searched = {"algo.lr_actor", "algo.lr_critic", "algo.tau", "algo.target_noise", "algo.batch_size"}
    assert set(best["best_params"]) == searched
    for run in runs:
        algo = run.config["algo"]
        assert 1e-4 <= algo["lr_actor"] <= 1e-3 and 1e-4 <= algo["lr_critic"] <= 1e-3
        assert 0.001 <= algo["tau"] <= 0.02 and 0.05 <= algo["target_noise"] <= 0.4
        assert algo["batch_size"] in (128, 256, 512)
    assert len({r.config["algo"]["lr_actor"] for r in runs}) == 3  # the sampler proposed different trials


GRID_WITH_A_FAILING_TRIAL = """\
# @package _global_
# the td3_optuna preset's sweeper settings over a grid of four batch sizes, two of which fail validation
# (learning_starts=200 must cover one batch). Three trials draw three different grid points, so at least one
# fails and at least one finishes; the grid is never exhausted (that makes optuna's grid sampler stop the study).
defaults:
  - override /hydra/sweeper: optuna
  - override /hydra/sweeper/sampler: grid
hydra:
  sweeper:
    direction: maximize
    n_trials: 3
    max_failure_rate: 1.0
    params:
      algo.batch_size: choice(64, 128, 100000, 200000)
"""


@HEAVY
def test_optuna_records_a_failed_trial_and_the_study_goes_on(tmp_path):
    preset = yaml.safe_load((CONF_DIR / "hparams_search" / "td3_optuna.yaml").read_text())
    assert preset["hydra"]["sweeper"]["max_failure_rate"] == 1.0  # what lets a study outlive a failed trial
    (tmp_path / "conf" / "hparams_search").mkdir(parents=True)
    (tmp_path / "conf" / "hparams_search" / "grid_fail.yaml").write_text(GRID_WITH_A_FAILING_TRIAL)
    tiny = [o for o in SWEEP_TINY if not o.startswith("algo.batch_size=")]  # the sweeper sets it
    result = run_cli(["--config-dir", str(tmp_path / "conf"), "-m", "hparams_search=grid_fail", *tiny], cwd=tmp_path)
    sweep = _sweep_dir(tmp_path)
    rows = _rows(sweep / "index.csv")
    too_big = {row["job"] for row in rows if "batch_size=100000" in row["overrides"] or
               "batch_size=200000" in row["overrides"]}
    assert len(rows) == 3 and 1 <= len(too_big) <= 2, rows
    index = assert_failed_jobs_recorded(sweep, result, dict.fromkeys(too_big, "learning_starts"), 3 - len(too_big))
    best = yaml.safe_load((sweep / "optimization_results.yaml").read_text())
    finished = [row for row in index if row["status"] == "finished"]
    assert best["best_params"]["algo.batch_size"] in (64, 128)
    assert best["best_value"] == pytest.approx(max(float(row["final_return"]) for row in finished))


EVERY_TRIAL_FAILS = """\
# @package _global_
# two trials whose batch sizes fail validation (learning_starts=200 must cover one batch): no trial completes
defaults:
  - override /hydra/sweeper: optuna
hydra:
  sweeper:
    direction: maximize
    n_trials: 2
    max_failure_rate: 1.0
    params:
      algo.batch_size: choice(100000, 200000)
"""


@HEAVY
def test_an_optuna_study_whose_every_trial_fails_still_lists_them(tmp_path):
    """Optuna's best_trial raises when no trial completed, so the end-of-sweep summary never came: the jobs'
    failures are listed before the one error line, and the exit is 1."""
    (tmp_path / "conf" / "hparams_search").mkdir(parents=True)
    (tmp_path / "conf" / "hparams_search" / "all_fail.yaml").write_text(EVERY_TRIAL_FAILS)
    tiny = [o for o in SWEEP_TINY if not o.startswith("algo.batch_size=")]
    result = run_cli(["--config-dir", str(tmp_path / "conf"), "-m", "hparams_search=all_fail", *tiny], cwd=tmp_path)
    sweep = _sweep_dir(tmp_path)
    assert result.returncode == 1, result.stderr[-3000:]
    assert f"sweep: 2 jobs: 2 failed; index: {sweep / 'index.csv'}" in result.stdout, result.stdout[-3000:]
    assert result.stdout.count("failed: error: learning_starts=200 is not allowed") == 2, result.stdout[-3000:]
    assert result.stderr.strip().splitlines()[-1] == (
        "error: no trial of the Optuna study completed (each one failed: see the jobs above), so it has no best "
        "trial and wrote no optimization_results.yaml")
    assert "Traceback" not in result.stdout + result.stderr


def test_a_sequential_sweep_of_every_algorithm_runs_every_job_after_a_failed_one(tmp_path):
    """Every registered algorithm (the registry's list) in one sweep, each with a failing job: each finished job
    has its HParams (its own keys) and rl-report gives each its variant."""
    algos = algo_options()
    result = run_cli(["-m", f"algo={','.join(algos)}", "seed=0,-1", *SWEEP_TINY], cwd=tmp_path)
    sweep = _sweep_dir(tmp_path)
    failed = {str(job): "seed=-1" for job in range(1, 2 * len(algos), 2)}
    index = assert_failed_jobs_recorded(sweep, result, failed, len(algos))
    finished = [read_run(sweep / row["dir"]) for row in index if row["status"] == "finished"]
    assert sorted(run.algo for run in finished) == sorted(algos)
    for run in finished:  # HParams for each, the algorithm's own keys included
        values, metrics = _hparams_events(run.path / "tb")
        assert values["algo.name"] == run.algo and "hparams/final_return" in metrics
        assert ("algo.lr_alpha" in values) == (run.algo == "sac")
        assert ("algo.lr_encoder" in values) == (run.algo == "td7")
    reported = report_cli(str(sweep), "--out", str(tmp_path / "report"))
    assert reported.returncode == 0, reported.stderr
    variants = {row["variant"] for row in _rows(tmp_path / "report" / "report.csv")}
    assert variants == set(algos)


def test_job_dirname_stays_short_flat_and_unique():
    short = job_dirname(3, "algo=td3,seed=1")
    assert short == "3_algo=td3,seed=1"
    assert job_dirname(0, "env.id=ns/Task-v0") == "0_env.id=ns~Task-v0"
    long_a, long_b = job_dirname(0, "x=" + "a" * 300), job_dirname(0, "x=" + "a" * 299 + "b")
    assert len(long_a) == JOB_DIRNAME_MAX and long_a != long_b and long_a.startswith("0_x=aaa")


def test_threads_per_job_follow_the_launcher():
    joblib = {"_target_": "hydra_plugins.hydra_joblib_launcher.joblib_launcher.JoblibLauncher"}
    assert threads_for_job({**joblib, "n_jobs": 2}, cores=8)[0] == 4
    assert threads_for_job({**joblib, "n_jobs": -1}, cores=8)[0] == 1
    assert threads_for_job({**joblib, "n_jobs": -2}, cores=8)[0] == 1  # 7 workers on 8 cores
    assert threads_for_job({**joblib, "n_jobs": 16}, cores=8)[0] == 1
    assert threads_for_job({**joblib, "n_jobs": 3}, cores=8)[0] == 2
    submitit = {"_target_": "hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher",
                "cpus_per_task": 6}
    assert threads_for_job(submitit, cores=64)[0] == 6
    ray = {"_target_": "hydra_plugins.hydra_ray_launcher.ray_launcher.RayLauncher",
           "ray": {"remote": {"num_cpus": 3}}}
    assert threads_for_job(ray, cores=64)[0] == 3
    assert threads_for_job({"_target_": "hydra._internal.core_plugins.basic_launcher.BasicLauncher"})[0] is None
    assert threads_for_job(None)[0] is None


def test_slurm_preset_turns_into_a_valid_sbatch_script(tmp_path):
    """No cluster here: compose the preset and let submitit write the sbatch script it would submit."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf
    from submitit.slurm.slurm import SlurmExecutor, _convert_mem, _make_sbatch_string

    from rl_cli.config.paths import CONF_DIR
    from rl_cli.config.schema import register_schemas

    register_schemas()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose(config_name="train", return_hydra_config=True,
                      overrides=["hydra/launcher=slurm", "hydra.launcher.partition=gpu",
                                 "hydra.launcher.gpus_per_node=1", "hydra.launcher.account=rl"])
    launcher = OmegaConf.to_container(cfg.hydra.launcher, resolve=False)
    assert launcher["_target_"].endswith("SlurmLauncher") and launcher["max_num_timeout"] == 10
    # the launcher's own translation: executor-level keys aside, names through submitit's equivalence table
    names = SlurmExecutor._equivalence_dict()
    params = {names.get(k, k): v for k, v in launcher.items()
              if k not in ("_target_", "submitit_folder", "max_num_timeout", "name")}
    params["mem"] = _convert_mem(params["mem"])
    script = _make_sbatch_string(command="rl-train", folder=tmp_path, **params)
    for directive in ("--partition=gpu", "--account=rl", "--time=1440", "--cpus-per-task=4", "--mem=16GB",
                      "--gpus-per-node=1", "--signal=USR2@120", "--nodes=1", "--ntasks-per-node=1"):
        assert f"#SBATCH {directive}\n" in script, directive

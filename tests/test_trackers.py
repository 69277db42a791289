"""Trackers for real, without network: W&B in offline mode (its .wandb run file read back with wandb's own protobuf
records) and MLflow on a local file store (read back with MLflow's own MlflowClient), through rl-train's entry."""

from __future__ import annotations

import csv
import json
import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

from .conftest import RL_TRAIN, TINY, compose_cfg, run_cli, train_cli


def wandb_pb2():
    """wandb's protobuf schema, imported when a case needs it (at collection it cost each xdist worker ~2 s)."""
    return pytest.importorskip("wandb.proto.wandb_internal_pb2")


def mlflow_client():
    """MLflow's client module, imported when a case needs it."""
    return pytest.importorskip("mlflow.tracking")


# InvertedPendulum renders offscreen through MuJoCo (Pendulum would need pygame), so the eval video is recorded too
TRACKED = [o for o in TINY if not o.startswith("env=")] + ["env=inverted_pendulum", "logger=many",
                                                          "eval.record_video=true", "eval.video_size=32"]
WANDB_BLOCK = 32768  # the .wandb file is a LevelDB-style log: 32 KiB blocks of records with 7-byte headers


def wandb_records(path: Path) -> list:
    """Every record of an offline W&B run file, decoded with wandb's own protobuf schema."""
    data = path.read_bytes()
    assert data[:4] == b":W&B", path
    records, pos, chunk = [], 7, b""
    while pos + 7 <= len(data):
        left = WANDB_BLOCK - pos % WANDB_BLOCK
        if left < 7:  # block trailer padding
            pos += left
            continue
        _crc, length, kind = struct.unpack("<IHB", data[pos:pos + 7])
        if length == 0 and kind == 0:
            pos += left
            continue
        chunk += data[pos + 7:pos + 7 + length]
        pos += 7 + length
        if kind in (1, 4):  # a full record, or the last piece of one
            record = wandb_pb2().Record()
            record.ParseFromString(chunk)
            records.append(record)
            chunk = b""
    return records


def wandb_run(run_dir: Path, exit_wait_s: float = 30.0) -> dict:
    """The run file's records, read again for up to ``exit_wait_s`` until its exit record is there: wandb-core's
    writer can put that last record on disk just after ``finish()`` has returned (seen once, in a loaded run)."""
    deadline = time.monotonic() + exit_wait_s
    while True:
        out = _read_wandb_run(run_dir)
        if out["exit"] is not None or time.monotonic() > deadline:
            return out
        time.sleep(0.2)


def _read_wandb_run(run_dir: Path) -> dict:
    (path,) = (run_dir / "wandb").glob("offline-run-*/run-*.wandb")
    out: dict = {"history": [], "summary": {}, "config": {}, "exit": None, "media": sorted(
        p.name for p in path.parent.glob("files/media/**/*.gif"))}
    for record in wandb_records(path):
        kind = record.WhichOneof("record_type")
        if kind == "run":
            out.update(id=record.run.run_id, group=record.run.run_group, project=record.run.project)
            out["config"] = {item.key: json.loads(item.value_json) for item in record.run.config.update}
        elif kind == "history":
            out["history"].append({"/".join(i.nested_key) or i.key: json.loads(i.value_json)
                                   for i in record.history.item})
        elif kind == "summary":
            out["summary"].update({"/".join(i.nested_key) or i.key: json.loads(i.value_json)
                                   for i in record.summary.update})
        elif kind == "exit":
            out["exit"] = record.exit.exit_code
    return out


def eval_rows(run_dir: Path) -> list[dict[str, str]]:
    with open(run_dir / "eval.csv", newline="") as handle:
        return list(csv.DictReader(handle))


@pytest.fixture(autouse=True)
def offline(monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")


@pytest.mark.slow
def test_a_sweep_logs_to_wandb_and_mlflow_one_group_and_experiment(tmp_path):
    sweep = tmp_path / "my_sweep"
    uri = f"file:{tmp_path / 'mlruns'}"
    result = train_cli("-m", "seed=0,1", *TRACKED, f"logger.mlflow.tracking_uri={uri}", f"hydra.sweep.dir={sweep}")
    assert result.returncode == 0, result.stderr[-3000:]
    assert "wandb:" not in result.stdout + result.stderr  # W&B's own console lines stay off
    jobs = sorted(p for p in sweep.iterdir() if (p / "eval.csv").is_file())
    assert [p.name for p in jobs] == ["0_seed=0", "1_seed=1"]

    runs = [wandb_run(job) for job in jobs]
    assert {r["group"] for r in runs} == {"my_sweep"} and len({r["id"] for r in runs}) == 2
    client = mlflow_client().MlflowClient(tracking_uri=uri)
    experiment = client.get_experiment_by_name("my_sweep")
    assert experiment is not None
    mlruns = {r.info.run_name: r for r in client.search_runs([experiment.experiment_id])}
    assert sorted(mlruns) == [p.name for p in jobs]

    for job, wb in zip(jobs, runs, strict=True):
        evals = eval_rows(job)
        returns = [float(r["return_mean"]) for r in evals]
        seed = int(job.name[-1])
        # W&B: the config, every eval row at its env step, the videos, the final and best return, a clean exit
        assert wb["config"]["seed"] == seed and wb["config"]["algo"]["name"] == "td3"
        logged = [(h["env_step"], h["eval/return_mean"]) for h in wb["history"] if "eval/return_mean" in h]
        assert logged == [(int(r["step"]), float(r["return_mean"])) for r in evals]
        assert any("loss/critic" in h for h in wb["history"])
        assert len(wb["media"]) == len(evals)  # one GIF per evaluation
        assert wb["summary"]["hparams/final_return"] == returns[-1]
        assert wb["summary"]["hparams/best_return"] == max(returns)
        assert wb["exit"] == 0
        # MLflow: params, metric history, videos and config as artifacts, FINISHED
        run = client.get_run(mlruns[job.name].info.run_id)
        assert run.info.status == "FINISHED"
        assert run.data.params["seed"] == str(seed) and run.data.params["algo.name"] == "td3"
        history = client.get_metric_history(run.info.run_id, "eval/return_mean")
        assert [(m.step, m.value) for m in history] == [(int(r["step"]), float(r["return_mean"])) for r in evals]
        assert run.data.metrics["hparams/final_return"] == returns[-1]
        assert run.data.metrics["hparams/best_return"] == max(returns)
        artifacts = {a.path for a in client.list_artifacts(run.info.run_id)}
        assert "config.yaml" in artifacts
        videos = client.list_artifacts(run.info.run_id, "eval/video")
        assert len(videos) == len(evals) and all(v.path.endswith(".gif") for v in videos)
        assert json.loads((job / "trackers.json").read_text()) == {"wandb": wb["id"], "mlflow": run.info.run_id}


@pytest.mark.slow
def test_a_single_run_uses_the_default_mlflow_experiment_and_no_wandb_group(tmp_path):
    uri = f"file:{tmp_path / 'mlruns'}"
    run_dir = tmp_path / "run"
    result = train_cli(*TINY, "logger=[wandb,mlflow]", f"logger.mlflow.tracking_uri={uri}",
                       "logger.wandb.tags=[quick]", f"hydra.run.dir={run_dir}")
    assert result.returncode == 0, result.stderr[-3000:]
    wb = wandb_run(run_dir)
    assert wb["group"] == "" and wb["project"] == "rl_cli" and wb["exit"] == 0
    client = mlflow_client().MlflowClient(tracking_uri=uri)
    (run,) = client.search_runs([client.get_experiment_by_name("rl_cli").experiment_id])
    assert run.info.run_name == "run" and run.info.status == "FINISHED"
    final = float(eval_rows(run_dir)[-1]["return_mean"])
    assert run.data.metrics["hparams/final_return"] == final == wb["summary"]["hparams/final_return"]


@pytest.mark.parametrize("backend", ["wandb", "mlflow"])
def test_a_missing_tracker_package_is_one_line_before_anything_runs(backend, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, backend, None)  # how Python marks a module as not importable
    run_dir = tmp_path / "run"
    result = train_cli(*TINY, f"logger={backend}", f"hydra.run.dir={run_dir}")
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: logger.{backend} needs the '{backend}' package"), lines
    assert f"pip install 'rl-cli[{backend}]'" in lines[0]
    assert not any((run_dir / name).exists() for name in ("eval.csv", "tb", ".hydra", "checkpoints"))


@pytest.mark.parametrize(("option", "backends"), [
    ([], {"tensorboard"}), (["logger=wandb"], {"wandb"}), (["logger=mlflow"], {"mlflow"}),
    (["logger=many"], {"tensorboard", "wandb", "mlflow"}), (["logger=[wandb,mlflow]"], {"wandb", "mlflow"}),
])
def test_logger_options_are_keyed_by_backend_so_they_compose(option, backends):
    cfg = compose_cfg(option)
    assert {key for key, value in cfg.logger.items() if value is not None} == backends
    if "wandb" in backends:
        assert cfg.logger.wandb.project == "rl_cli" and cfg.logger.wandb.group is None


def test_bad_wandb_mode_is_refused():
    result = train_cli(*TINY, "logger=wandb", "logger.wandb.mode=sometimes")
    assert result.returncode == 2
    assert result.stderr.strip() == ("error: logger.wandb.mode='sometimes' is not allowed: must be one of online, "
                                     "offline, disabled or null")


@pytest.mark.slow
def test_a_resumed_run_continues_its_mlflow_run(tmp_path):
    uri = f"file:{tmp_path / 'mlruns'}"
    run_dir = tmp_path / "run"
    args = [*TINY, "logger=mlflow", f"logger.mlflow.tracking_uri={uri}", f"hydra.run.dir={run_dir}"]
    first = train_cli(*args)
    assert first.returncode == 0, first.stderr[-2000:]
    again = train_cli(*[a for a in args if not a.startswith("total_steps=")], "total_steps=600", "resume=auto")
    assert again.returncode == 0, again.stderr[-2000:]
    client = mlflow_client().MlflowClient(tracking_uri=uri)
    (run,) = client.search_runs([client.get_experiment_by_name("rl_cli").experiment_id])
    assert json.loads((run_dir / "trackers.json").read_text()) == {"mlflow": run.info.run_id}
    history = client.get_metric_history(run.info.run_id, "eval/return_mean")
    assert [m.step for m in history] == [200, 400, 600] and run.info.status == "FINISHED"


@pytest.mark.slow
def test_an_unreachable_mlflow_server_is_one_line_quickly_and_leaves_the_run_dir_as_it_was(tmp_path):
    """A server that is not there: MLflow's client retried for over four minutes, and .hydra/, the CSVs and tb/ were
    left, so the fixed rerun was refused. Now one try, one line, exit 2, and the fixed rerun goes ahead."""
    run_dir = tmp_path / "run"
    args = [*TINY, f"hydra.run.dir={run_dir}"]
    started = time.monotonic()
    bad = train_cli(*args, "logger=mlflow", "logger.mlflow.tracking_uri=http://127.0.0.1:9")  # nothing listens
    assert time.monotonic() - started < 120, "the start waited for retries"
    assert bad.returncode == 2, bad.stderr[-2000:]
    lines = bad.stderr.strip().splitlines()
    assert lines[-1].startswith("error: logger.mlflow.tracking_uri='http://127.0.0.1:9': could not start a run")
    assert not any((run_dir / name).exists() for name in (".hydra", "train.csv", "eval.csv", "tb", "checkpoints"))
    fixed = train_cli(*args, "logger=mlflow", f"logger.mlflow.tracking_uri=file:{tmp_path / 'mlruns'}")
    assert fixed.returncode == 0, fixed.stderr[-2000:]


@pytest.mark.slow
def test_a_bad_wandb_mode_in_the_environment_leaves_the_run_dir_as_it_was(tmp_path):
    """Two processes, as a user runs them (wandb keeps the first settings it read for the life of a process)."""
    run_dir = tmp_path / "run"
    args = [*TINY, "logger=wandb", f"hydra.run.dir={run_dir}"]
    bad = run_cli(args, cwd=tmp_path, env={"WANDB_MODE": "sometimes"})
    assert bad.returncode == 2, bad.stderr[-2000:]
    assert bad.stderr.strip().splitlines()[-1].startswith("error: logger.wandb: could not start a run")
    assert not any((run_dir / name).exists() for name in (".hydra", "train.csv", "eval.csv", "tb", "checkpoints"))
    fixed = run_cli(args, cwd=tmp_path, env={"WANDB_MODE": "offline"})
    assert fixed.returncode == 0, fixed.stderr[-2000:]


@pytest.mark.slow
def test_mlflow_tracking_uri_in_the_environment_is_taken_like_the_config_key(tmp_path, monkeypatch):
    """MLflow's own MLFLOW_TRACKING_URI (what tracking_uri: null documents) with a file: store was refused ("the
    filesystem tracking backend ... is in maintenance mode") where the same URI as the config key worked."""
    uri = f"file:{tmp_path / 'mlruns'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    monkeypatch.delenv("MLFLOW_ALLOW_FILE_STORE", raising=False)
    result = train_cli(*TINY, "logger=mlflow", f"hydra.run.dir={tmp_path / 'run'}")
    assert result.returncode == 0, result.stderr[-2000:]
    client = mlflow_client().MlflowClient(tracking_uri=uri)
    (run,) = client.search_runs([client.get_experiment_by_name("rl_cli").experiment_id])
    assert [m.step for m in client.get_metric_history(run.info.run_id, "eval/return_mean")] == [200, 400]


KILLED = ["env=pendulum", "total_steps=900", "learning_starts=200", "algo.batch_size=64", "eval.every=300",
          "eval.episodes=1", "log.every=100", "checkpoint.every=300", "log.progress=false", "threads=1",
          "logger=[wandb,mlflow]"]


def csv_column(path: Path, name: str) -> list[float]:
    with open(path, newline="") as handle:
        return [float(row[name]) for row in csv.DictReader(handle)]


def wandb_points(run_dir: Path, tag: str) -> list[tuple[int, float]]:
    """(env_step, value) of every W&B history row holding ``tag``, over all the run files of the run's id (one per
    process that ran it), in the order written."""
    paths = sorted((run_dir / "wandb").glob("*run-*/run-*.wandb"))
    rows = [{"/".join(i.nested_key) or i.key: json.loads(i.value_json) for i in r.history.item}
            for path in paths for r in wandb_records(path) if r.WhichOneof("record_type") == "history"]
    return [(int(row["env_step"]), row[tag]) for row in rows if tag in row]


@pytest.mark.slow
def test_a_run_killed_with_its_group_and_resumed_leaves_every_row_in_each_tracker_once(tmp_path, monkeypatch):
    """SIGKILL to the process group (wandb-core with it) after a checkpoint and after rows beyond it: W&B had lost
    what wandb-core had not written (all of it, in the issue's case), and MLflow held the rows after the checkpoint
    that the resumed run makes again. After resume=auto each holds every train.csv and eval.csv row exactly once."""
    monkeypatch.setenv("MLFLOW_ALLOW_FILE_STORE", "true")  # for this test's own client (the runs set it themselves)
    uri = f"file:{tmp_path / 'mlruns'}"
    run_dir = tmp_path / "run"
    args = [*KILLED, f"logger.mlflow.tracking_uri={uri}", f"hydra.run.dir={run_dir}"]
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    proc = subprocess.Popen([str(RL_TRAIN), *args], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    client = mlflow_client().MlflowClient(tracking_uri=uri)
    deadline = time.monotonic() + 180
    while not (list((run_dir / "checkpoints").glob("step_*.pt")) and 400 in _steps(run_dir / "train.csv")):
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()[1][-2000:]
        time.sleep(0.05)
    (mlrun,) = client.search_runs([client.get_experiment_by_name("rl_cli").experiment_id])
    # the train row at 400 goes to the CSV first, then to the trackers: kill once MLflow holds it (past step_300.pt)
    while 400 not in {m.step for m in client.get_metric_history(mlrun.info.run_id, "perf/sps")}:
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()[1][-2000:]
        time.sleep(0.01)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()

    resumed = run_cli([*args, "resume=auto"], cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert "resuming from" in resumed.stdout
    train_steps = _steps(run_dir / "train.csv")
    eval_steps, eval_returns = _steps(run_dir / "eval.csv"), csv_column(run_dir / "eval.csv", "return_mean")
    assert train_steps == list(range(100, 901, 100)) and eval_steps == [300, 600, 900]

    wb_train = wandb_points(run_dir, "perf/sps")
    assert sorted(step for step, _ in wb_train) == train_steps
    assert sorted(wandb_points(run_dir, "eval/return_mean")) == list(zip(eval_steps, eval_returns, strict=True))
    assert len(list((run_dir / "wandb").glob("offline-run-*/run-*.wandb"))) == 2  # one run id, two processes

    ml_train = client.get_metric_history(mlrun.info.run_id, "perf/sps")
    assert sorted(m.step for m in ml_train) == train_steps
    ml_eval = client.get_metric_history(mlrun.info.run_id, "eval/return_mean")
    assert sorted((m.step, m.value) for m in ml_eval) == list(zip(eval_steps, eval_returns, strict=True))
    assert client.get_run(mlrun.info.run_id).info.status == "FINISHED"


def _steps(path: Path) -> list[int]:
    try:
        return [int(line.split(",")[0]) for line in path.read_text().splitlines()[1:] if line]
    except (OSError, ValueError):
        return []


@pytest.mark.slow
def test_the_wandb_run_file_reader_stops_at_a_torn_tail(tmp_path):
    """What a resumed run counts as held (rl_cli/rundir/wandb_log.py): every whole record before a cut, none
    after, and nothing from a chunk whose bytes were changed."""
    from rl_cli.rundir import wandb_log

    result = train_cli(*TINY, "logger=wandb", f"hydra.run.dir={tmp_path / 'run'}")
    assert result.returncode == 0, result.stderr[-2000:]
    assert wandb_run(tmp_path / "run")["exit"] == 0  # wandb-core has written the whole file
    (path,) = (tmp_path / "run" / "wandb").glob("offline-run-*/run-*.wandb")
    whole = list(wandb_log.history(path))
    assert [row["env_step"] for row in whole if "perf/sps" in row] == _steps(tmp_path / "run" / "train.csv")
    data = path.read_bytes()
    reference = wandb_records(path)
    for cut in (len(data) // 3, len(data) // 2, len(data) - 3):
        torn = tmp_path / f"torn_{cut}.wandb"
        torn.write_bytes(data[:cut])
        got = [r.SerializeToString() for r in wandb_log.records(torn)]
        assert 0 < len(got) < len(reference)
        assert got == [r.SerializeToString() for r in reference[:len(got)]]
    damaged = bytearray(data)
    damaged[len(data) // 2] ^= 0xFF
    (tmp_path / "damaged.wandb").write_bytes(bytes(damaged))
    got = [r.SerializeToString() for r in wandb_log.records(tmp_path / "damaged.wandb")]
    assert got == [r.SerializeToString() for r in reference[:len(got)]] and len(got) < len(reference)

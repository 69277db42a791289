"""Trust, second round (issue 21), through the real CLIs: a signal stops a whole sweep under every launcher, log
repair never deletes a valid row, a buffer file belongs to its checkpoint, results never collide and runs count
once, and the small promises (a Ctrl-C during start-up, a run without updates, a run dir that cannot be written)."""

from __future__ import annotations

import csv
import glob
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from rl_cli.rundir.checkpoint import CHECKSUM_KEY, TIE_KEY, load
from rl_cli.rundir.directory import damaged_path, repair_csv

from .conftest import RL_TRAIN, TINY, eval_cli, report_cli, train_cli

rl_train, rl_eval, rl_report = train_cli, eval_cli, report_cli


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> Path:
    """A TINY run (checkpoints at 200 and 400) that the cases copy, never modify."""
    run = tmp_path_factory.mktemp("finished") / "run"
    assert rl_train(*TINY, f"hydra.run.dir={run}").returncode == 0
    return run


@pytest.fixture(scope="module")
def reference_600(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("ref600") / "run"
    assert rl_train(*TINY, "total_steps=600", f"hydra.run.dir={run}").returncode == 0
    return run


def copy_run(source: Path, target: Path) -> Path:
    shutil.copytree(source, target, symlinks=True)
    return target


def warnings(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.startswith("warning: ")]


# --- 3. log repair never deletes a valid row ----------------------------------------------------------------------


def reference_repair(lines: list[str], step: int) -> tuple[list[str], list[str]]:
    """Plain reference: (kept, set aside) for a CSV body cut at ``step``."""
    kept, aside = [], []
    for line in lines:
        fields = line.rstrip("\n").split(",")
        ok = line.endswith("\n") and len(fields) == 3 and fields[0].isdigit()
        try:
            ok = ok and all(f == "" or float(f) is not None for f in fields[1:])
        except ValueError:
            ok = False
        if ok and int(fields[0]) <= step:
            kept.append(line)
        elif not ok and not (fields[0].isdigit() and int(fields[0]) > step):
            aside.append(line if line.endswith("\n") else line + "\n")
    return kept, aside


@pytest.mark.parametrize("body", [
    ["100,1,2\n", "200,3,4\n", "300,5,6\n", "400,7,"],  # torn at exactly the checkpoint's step
    ["100,1,2\n", "2x0,3,4\n", "300,5,6\n", "400,7,8\n"],  # damaged in the middle: the rows after it stay
    ["100,1,2\n", "200,oops,4\n", "300,5,6\n"],  # a garbage field
    ["100,1,2\n", "\x00\x00\x00\n", "300,5,6\n", "500,9,9\n"],  # NULs from a crash, a row after the step
    ["100,1,2\n", "200,3\n", "300,5,6\n", "600,1"],  # a short row; a torn row past the step is dropped silently
    ["100,1,2\n", "200,3,4\n"],  # nothing to repair
])
def test_repair_keeps_every_valid_row_and_sets_the_damaged_ones_aside(body, tmp_path, capsys):
    path = tmp_path / "eval.csv"
    path.write_text("step,a,b\n" + "".join(body))
    repair = repair_csv(path, 400)
    kept, aside = reference_repair(body, 400)
    assert path.read_text() == "step,a,b\n" + "".join(kept)
    assert (damaged_path(path).read_text() if damaged_path(path).exists() else "") == "".join(aside)
    assert len(repair.set_aside) == len(aside)
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == (1 if aside else 0) and (not aside or str(damaged_path(path)) in lines[0])


def test_a_torn_header_sets_the_whole_file_aside(tmp_path):
    path = tmp_path / "train.csv"
    path.write_text("step,upd")
    repair_csv(path, 400)
    assert path.read_text() == "" and damaged_path(path).read_text() == "step,upd\n"


@pytest.mark.parametrize("header", ["st\x00p,a,b\n", "step,a\n", "step,a,b,c\n", "garbage\n"])
def test_a_damaged_header_is_replaced_and_every_row_under_it_kept(header, tmp_path, capsys):
    """A damaged header line once sent every valid row to .damaged and kept itself, so rl-report could no longer
    read the run: the writer's own header takes its place, and only the header line is set aside."""
    path = tmp_path / "eval.csv"
    body = ["100,1,2\n", "200,3,4\n", "300,5,6\n"]
    path.write_text(header + "".join(body))
    repair = repair_csv(path, 400, ("step", "a", "b"))
    assert path.read_text() == "step,a,b\n" + "".join(body)
    assert damaged_path(path).read_text() == (header if header.endswith("\n") else header + "\n")
    assert repair.set_aside == [1] and repair.last_step == 300
    assert "(line 1) set aside" in capsys.readouterr().err


def test_a_row_whose_step_does_not_follow_is_set_aside_with_a_warning(tmp_path, capsys):
    """A duplicated row out of order was kept silently; rl-report then read the file as two runs' rows."""
    path = tmp_path / "eval.csv"
    path.write_text("step,a,b\n100,1,2\n200,3,4\n100,1,2\n300,5,6\n")
    repair = repair_csv(path, 400, ("step", "a", "b"))
    assert path.read_text() == "step,a,b\n100,1,2\n200,3,4\n300,5,6\n"
    assert damaged_path(path).read_text() == "100,1,2\n" and repair.set_aside == [4]
    assert "(line 4) set aside" in capsys.readouterr().err


# make test only (make test-fast keeps test_trust.py's torn last rows)
@pytest.mark.slow
def test_a_resume_over_a_damaged_eval_header_gives_the_uninterrupted_runs_log(finished_run, reference_600, tmp_path):
    run = copy_run(finished_run, tmp_path / "run")
    text = (run / "eval.csv").read_text()
    (run / "eval.csv").write_text("st@p" + text[4:])  # the header's first field overwritten in place
    result = rl_train(*TINY, "total_steps=600", "resume=auto", f"hydra.run.dir={run}")
    assert result.returncode == 0, result.stderr
    assert (run / "eval.csv").read_bytes() == (reference_600 / "eval.csv").read_bytes()
    assert len(warnings(result.stderr)) == 1 and "eval.csv.damaged" in result.stderr


def test_an_eval_row_torn_at_the_checkpoints_step_is_recomputed(finished_run, reference_600, tmp_path):
    run = copy_run(finished_run, tmp_path / "run")
    text = (run / "eval.csv").read_text()
    assert text.splitlines()[-1].startswith("400,")
    (run / "eval.csv").write_text(text[:-12])  # the kill tore the row of step 400, the checkpoint's own
    result = rl_train(*TINY, "total_steps=600", "resume=auto", f"hydra.run.dir={run}")
    assert result.returncode == 0, result.stderr
    assert (run / "eval.csv").read_bytes() == (reference_600 / "eval.csv").read_bytes()  # no row missing
    assert len(warnings(result.stderr)) == 1 and "eval.csv.damaged" in result.stderr


def test_a_damaged_train_row_in_the_middle_keeps_the_rows_after_it(finished_run, reference_600, tmp_path):
    run = copy_run(finished_run, tmp_path / "run")
    lines = (run / "train.csv").read_text().splitlines(keepends=True)
    broken = lines[2]
    lines[2] = "\x00" * 10 + "\n"
    (run / "train.csv").write_text("".join(lines))
    result = rl_train(*TINY, "total_steps=600", "resume=auto", f"hydra.run.dir={run}")
    assert result.returncode == 0, result.stderr
    steps = [row.split(",")[0] for row in (run / "train.csv").read_text().splitlines()[1:]]
    assert steps == ["100", "300", "400", "500", "600"]  # only the damaged one (step 200) is gone from the file
    assert (run / "train.csv.damaged").read_text() == "\x00" * 10 + "\n" and broken not in lines
    assert (run / "eval.csv").read_bytes() == (reference_600 / "eval.csv").read_bytes()


# --- 4. a replay-buffer file belongs to its checkpoint ------------------------------------------------------------


# make test only (make test-fast keeps test_trust.py's damaged replay buffer file)
@pytest.mark.slow
def test_an_earlier_steps_buffer_under_the_newest_checkpoint_falls_back_to_the_previous_pair(finished_run, tmp_path):
    run = copy_run(finished_run, tmp_path / "run")
    ckpts = run / "checkpoints"
    shutil.copyfile(ckpts / "step_0000000200.buffer.pt", ckpts / "step_0000000400.buffer.pt")
    result = rl_train(*TINY, "total_steps=600", "resume=auto", f"hydra.run.dir={run}")
    assert result.returncode == 0, result.stderr
    (line,) = warnings(result.stderr)
    assert "step_0000000400.buffer.pt is not the one written with" in line and "step 200" in line
    assert "resuming from" in result.stdout and "step_0000000200.pt at step 200" in result.stdout


# make test only (make test-fast keeps test_trust.py's damaged replay buffer file)
@pytest.mark.slow
def test_another_runs_buffer_of_the_same_step_and_size_is_refused(finished_run, tmp_path):
    run = copy_run(finished_run, tmp_path / "run")
    other = tmp_path / "other"
    assert rl_train(*TINY, "seed=5", f"hydra.run.dir={other}").returncode == 0
    name = "step_0000000400.buffer.pt"
    assert load(other / "checkpoints" / name)["size"] == load(run / "checkpoints" / name)["size"]
    shutil.copyfile(other / "checkpoints" / name, run / "checkpoints" / name)
    result = rl_train(*TINY, "total_steps=600", "resume=auto", f"hydra.run.dir={run}")
    assert result.returncode == 0, result.stderr
    (line,) = warnings(result.stderr)
    assert "(another run)" in line and "at step 200" in result.stdout


def test_resuming_a_named_checkpoint_with_a_foreign_buffer_is_one_line(finished_run, tmp_path):
    run = copy_run(finished_run, tmp_path / "run")
    ckpts = run / "checkpoints"
    shutil.copyfile(ckpts / "step_0000000200.buffer.pt", ckpts / "step_0000000400.buffer.pt")
    result = rl_train(*TINY, "total_steps=600", f"resume={ckpts / 'step_0000000400.pt'}",
                      f"hydra.run.dir={tmp_path / 'new'}")
    assert result.returncode == 2
    (line,) = [x for x in result.stderr.splitlines() if x.strip()]
    assert line.startswith("error: replay buffer") and "not the one written with" in line
    assert not (tmp_path / "new" / "eval.csv").exists()


def test_a_checkpoint_from_before_the_tie_still_loads_and_resumes_exactly(finished_run, reference_600, tmp_path):
    run = copy_run(finished_run, tmp_path / "run")
    for step in ("0000000200", "0000000400"):
        path, buffer_path = run / "checkpoints" / f"step_{step}.pt", run / "checkpoints" / f"step_{step}.buffer.pt"
        state, buffer = load(path), load(buffer_path)
        assert state.pop("buffer_tie")["step"] == int(step) and buffer.pop(TIE_KEY)["step"] == int(step)
        state.pop(CHECKSUM_KEY), buffer.pop(CHECKSUM_KEY)  # files from before the tie had no checksum either
        torch.save(state, path)
        torch.save(buffer, buffer_path)
    os.unlink(run / "checkpoints" / "last.pt")
    result = rl_train(*TINY, "total_steps=600", "resume=auto", f"hydra.run.dir={run}")
    assert result.returncode == 0 and not warnings(result.stderr), result.stderr
    assert (run / "eval.csv").read_bytes() == (reference_600 / "eval.csv").read_bytes()


def test_each_checkpoint_and_its_buffer_carry_the_same_tie(finished_run):
    ckpts = finished_run / "checkpoints"
    ties = []
    for step in (200, 400):
        state = load(ckpts / f"step_{step:010d}.pt")
        buffer = load(ckpts / state["buffer_file"])
        assert state["buffer_tie"] == buffer[TIE_KEY]
        assert state["buffer_tie"]["step"] == step and state["buffer_tie"]["size"] == buffer["size"]
        ties.append(state["buffer_tie"]["run_id"])
    assert ties[0] == ties[1] and len(ties[0]) == 32


# --- 5. results never collide, and runs count once ------------------------------------------------------------------


def test_two_runs_with_the_same_basename_get_two_results(finished_run, tmp_path):
    home = copy_run(finished_run, tmp_path / "home")
    a = copy_run(finished_run, tmp_path / "sweepA" / "0_seed=0")
    b = copy_run(finished_run, tmp_path / "sweepB" / "0_seed=0")  # every sweep's first job has this name
    for other in (a, b):
        result = rl_eval(f"run={home}", f"checkpoint={other / 'checkpoints' / 'last.pt'}", "episodes=1")
        assert result.returncode == 0, result.stderr
    results = sorted((home / "eval").glob("0_seed=0-*_last_step400_1ep_seed10000.json"))
    assert len(results) == 2
    assert {json.loads(p.read_text())["checkpoint"] for p in results} == \
        {str(a / "checkpoints" / "last.pt"), str(b / "checkpoints" / "last.pt")}


@pytest.mark.parametrize("twice", ["same", "parent_and_child", "through_a_link"])
def test_rl_report_counts_a_run_reached_twice_once(twice, finished_run, tmp_path):
    run = copy_run(finished_run, tmp_path / "sweep" / "0_seed=0")
    second = {"same": run, "parent_and_child": tmp_path / "sweep", "through_a_link": tmp_path / "link"}[twice]
    if twice == "through_a_link":
        second.symlink_to(run)
    result = rl_report(str(run), str(second), "--out", str(tmp_path / "report"))
    assert result.returncode == 0, result.stderr
    from rl_cli.analysis.run_reader import find_runs

    assert len(find_runs([run, second])) == 1
    assert len(find_runs([run, copy_run(finished_run, tmp_path / "sweep" / "1_seed=1")])) == 2


# --- 6. small promises --------------------------------------------------------------------------------------------


def test_a_run_without_updates_says_so(tmp_path):
    result = rl_train(*TINY, "total_steps=200", "learning_starts=200", f"hydra.run.dir={tmp_path / 'run'}")
    assert result.returncode == 0, result.stderr
    (line,) = warnings(result.stderr)
    assert "total_steps=200 <= learning_starts=200: no update happens" in line
    rows = list(csv.DictReader((tmp_path / "run" / "train.csv").read_text().splitlines()))
    assert rows and all(row["updates"] == "0" for row in rows)
    quiet = rl_train(*TINY, f"hydra.run.dir={tmp_path / 'run2'}")
    assert not warnings(quiet.stderr)


def _make_unwritable(run: Path, on: bool) -> None:
    """Read-only for this process: mode 555, or (root ignores the mode bits) the immutable attribute."""
    if os.geteuid() != 0:
        run.chmod(0o555 if on else 0o755)
        return
    if shutil.which("chattr") is None or subprocess.run(["chattr", "+i" if on else "-i", str(run)]).returncode:
        pytest.skip("root without chattr: no way to make a directory read-only here")


def test_a_run_dir_that_cannot_be_written_is_one_line_naming_it(tmp_path):
    run = tmp_path / "ro"
    run.mkdir()
    _make_unwritable(run, True)
    try:
        result = subprocess.run([str(RL_TRAIN), *TINY, f"hydra.run.dir={run}"], cwd=tmp_path, capture_output=True,
                                text=True, timeout=120, env={k: v for k, v in os.environ.items()
                                                              if k != "HYDRA_FULL_ERROR"})
    finally:
        _make_unwritable(run, False)
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == 2, result.stderr
    assert len(lines) == 1 and lines[0].startswith(f"error: hydra.run.dir={run}: cannot write there"), lines
    assert "unexpected" not in result.stderr and list(run.iterdir()) == []


def test_one_ctrl_c_during_start_up_stops_before_anything_is_written(tmp_path):
    run = tmp_path / "run"
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    proc = subprocess.Popen([str(RL_TRAIN), *TINY, f"hydra.run.dir={run}"], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    assert proc.stdout.readline().startswith("run directory:")  # torch, gymnasium, the envs still to load
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    lines = [line for line in err.splitlines() if line.strip()]
    assert proc.returncode == 130, err
    assert lines == ["stopped by SIGINT during start-up, before anything was written"], err
    assert "FakeTensor" not in out + err and "second Ctrl-C" not in err
    assert sorted(p.name for p in run.iterdir()) == [".rl_cli.lock", "train.log"]  # the lock and Hydra's log


# --- 1. a signal stops the whole sweep, under every launcher ------------------------------------------------------

# 64-64 networks: what is tested is how the sweep stops and resumes, not the width
SWEEP = ["env=pendulum", "total_steps=30000", "learning_starts=200", "algo.batch_size=64", "eval.every=1000",
         "eval.episodes=1", "log.every=500", "checkpoint.every=1000", "log.progress=false", "seed=0,1,2",
         "network.hidden_sizes=[64,64]"]
LAUNCHER = {"basic": ["threads=1"], "parallel": ["hydra/launcher=parallel", "hydra.launcher.n_jobs=2"],
            "submitit": ["hydra/launcher=submitit"]}


def _descendants(pid: int) -> set[int]:
    children: dict[int, list[int]] = {}
    for stat in glob.glob("/proc/[0-9]*/stat"):
        try:
            fields = Path(stat).read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        children.setdefault(int(fields[1]), []).append(int(stat.split("/")[2]))
    found, todo = set(), [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.add(child)
            todo.append(child)
    return found


def _alive(pids: set[int]) -> set[int]:
    alive = set()
    for pid in pids:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if state != "Z":
            alive.add(pid)
    return alive


def start_sweep(root: Path, launcher: str, *extra: str, env: dict | None = None) -> subprocess.Popen:
    full_env = {**{k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}, **(env or {})}
    return subprocess.Popen([str(RL_TRAIN), "-m", f"hydra.sweep.dir={root / 'sweep'}", *LAUNCHER[launcher], *SWEEP,
                             *extra], cwd=root, env=full_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)


def wait_for_checkpoints(proc: subprocess.Popen, root: Path, count: int) -> set[int]:
    """Until ``count`` jobs have a checkpoint; returns the sweep's processes seen meanwhile."""
    seen: set[int] = set()
    deadline = time.monotonic() + 240
    while len(glob.glob(str(root / "sweep" / "*" / "checkpoints" / "last.pt"))) < count:
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        seen |= _descendants(proc.pid)
        time.sleep(0.2)
    return seen | _descendants(proc.pid)


def _index(root: Path) -> list[dict[str, str]]:
    with open(root / "sweep" / "index.csv", newline="") as handle:
        return list(csv.DictReader(handle))


@pytest.mark.slow
@pytest.mark.parametrize("launcher,signum,target", [
    ("basic", signal.SIGTERM, "process"), ("basic", signal.SIGINT, "group"),
    ("parallel", signal.SIGINT, "group"), ("parallel", signal.SIGTERM, "process"),
    ("submitit", signal.SIGINT, "group"), ("submitit", signal.SIGTERM, "process"),
])
def test_a_signal_stops_the_whole_sweep(launcher, signum, target, tmp_path):
    proc = start_sweep(tmp_path, launcher)
    running = 1 if launcher == "basic" else 2
    seen = wait_for_checkpoints(proc, tmp_path, running)
    if target == "group":
        os.killpg(proc.pid, signum)
    else:
        proc.send_signal(signum)
    out, err = proc.communicate(timeout=240)
    assert proc.returncode == 128 + signum, err[-3000:]
    summary = [line for line in out.splitlines() if line.startswith("sweep")]
    assert len(summary) == 1 and summary[0].startswith(f"sweep stopped by {signal.Signals(signum).name}:"), out
    assert "Error executing job" not in out + err and "Traceback" not in out + err
    rows = _index(tmp_path)
    # every job directory has its row: a job handed over after the stop (joblib's third) never began, and says so
    jobs = [p.name for p in (tmp_path / "sweep").iterdir() if p.is_dir() and not p.name.startswith(".")]
    assert sorted(row["dir"] for row in rows) == sorted(jobs)  # (.submitit/ is the launcher's own)
    not_started = [row for row in rows if row["error"].startswith("not started")]
    for row in not_started:
        assert row["status"] == "stopped"
        assert row["error"] == f"not started: the sweep was stopped by {signal.Signals(signum).name}; nothing was run"
        assert sorted(p.name for p in (tmp_path / "sweep" / row["dir"]).iterdir()) == ["stopped.txt", "train.log"]
    if launcher == "parallel":
        assert [row["dir"] for row in not_started] == ["2_seed=2"], rows  # 3 jobs, 2 workers
    stopped = [row for row in rows if row["status"] == "stopped" and row not in not_started]
    assert stopped and all(row["status"] in ("stopped", "finished") for row in rows), rows
    for row in stopped:  # which job stopped where, and its checkpoint is complete
        step = int(row["error"].split(" at step ")[1].split(";")[0])
        job = tmp_path / "sweep" / row["dir"]
        assert load(job / "checkpoints" / "last.pt")["counters"]["step"] == step
        assert not [p for p in (job / "checkpoints").iterdir() if p.name.startswith(".")]
    if launcher == "basic":
        assert [row["job"] for row in rows] == ["0"]  # jobs 1 and 2 never started
    time.sleep(2)
    assert not _alive(seen - {proc.pid}), "a process of the sweep was left behind"
    if (launcher, target) in (("basic", "process"), ("parallel", "group")):
        again = subprocess.run([str(RL_TRAIN), "-m", f"hydra.sweep.dir={tmp_path / 'sweep'}", *LAUNCHER[launcher],
                                *[o for o in SWEEP if not o.startswith("total_steps")], "total_steps=1500",
                                "resume=auto"], cwd=tmp_path, capture_output=True, text=True, timeout=600)
        assert again.returncode == 0, again.stderr[-3000:]
        assert again.stdout.count("resuming from") == len(stopped)
        assert {row["status"] for row in _index(tmp_path)} == {"finished"} and len(_index(tmp_path)) == 3


# after the first checkpoint (step 1000) every env step makes 8 updates of 1024-wide networks on batches of 1000
# (seconds per step): the SIGTERM finds both jobs inside a step, so neither can write its stop checkpoint in time
BUSY_AFTER_FIRST_CHECKPOINT = ["learning_starts=1000", "network.hidden_sizes=[1024,1024]", "algo.batch_size=1000",
                               "algo.utd=8"]


@pytest.mark.slow
def test_a_job_that_does_not_stop_within_the_grace_period_is_killed(tmp_path):
    """A grace of 0 s and two jobs busy in long steps: the parent kills both and names each in one warning line;
    each keeps its previous checkpoint (last.pt at step 1000) and no stop record; the sweep still ends with its
    index and its line."""
    proc = start_sweep(tmp_path, "parallel", *BUSY_AFTER_FIRST_CHECKPOINT, env={"RL_CLI_STOP_GRACE_S": "0"})
    seen = wait_for_checkpoints(proc, tmp_path, 2)
    os.killpg(proc.pid, signal.SIGTERM)
    out, err = proc.communicate(timeout=240)
    assert proc.returncode == 143, err[-3000:]
    assert len([line for line in out.splitlines() if line.startswith("sweep stopped by SIGTERM:")]) == 1, out
    assert (tmp_path / "sweep" / "index.csv").is_file()
    killed = re.findall(r"^warning: job (\S+) \(pid \d+\) wrote no stop checkpoint within 0 s \(RL_CLI_STOP_GRACE_S\): "
                        r"killed; its previous checkpoint stays valid$", err, flags=re.MULTILINE)
    started = sorted(job.parent.name for job in (tmp_path / "sweep").glob("*/checkpoints"))
    assert sorted(killed) == started == ["0_seed=0", "1_seed=1"], err[-3000:]
    for name in started:
        job = tmp_path / "sweep" / name
        assert load(job / "checkpoints" / "last.pt")["counters"]["step"] == 1000  # the previous one, complete
        assert not (job / "stopped.txt").exists()
    time.sleep(2)
    assert not _alive(seen - {proc.pid})


@pytest.mark.slow
def test_a_job_stops_with_a_checkpoint_when_the_sweeps_parent_dies(tmp_path):
    proc = start_sweep(tmp_path, "parallel")
    seen = wait_for_checkpoints(proc, tmp_path, 2)
    proc.kill()  # SIGKILL: no chance to forward anything
    proc.communicate(timeout=60)
    deadline = time.monotonic() + 120
    while _alive(seen - {proc.pid}) and time.monotonic() < deadline:
        time.sleep(0.5)
    assert not _alive(seen - {proc.pid}), "jobs outlived the sweep's parent"
    stops = sorted((tmp_path / "sweep").glob("*/stopped.txt"))
    assert len(stops) == 2
    for stop in stops:
        step = int(stop.read_text().split(" at step ")[1].split(";")[0])
        assert load(stop.parent / "checkpoints" / "last.pt")["counters"]["step"] == step


def test_a_stopped_job_is_a_row_of_its_own_in_the_index(finished_run, tmp_path):
    from rl_cli.analysis.run_reader import STOP_FILE, sweep_rows

    job = copy_run(finished_run, tmp_path / "sweep" / "0_seed0")
    (job / STOP_FILE).write_text("stopped by SIGTERM at step 400; checkpoint: x.pt\n")
    copy_run(finished_run, tmp_path / "sweep" / "1_seed1")
    rows = sweep_rows(tmp_path / "sweep")
    assert [(row["job"], row["status"]) for row in rows] == [(0, "stopped"), (1, "finished")]
    assert rows[0]["error"].startswith("stopped by SIGTERM at step 400")
    resumed = rl_train(*TINY, "total_steps=600", "resume=auto", f"hydra.run.dir={job}")
    assert resumed.returncode == 0 and not (job / STOP_FILE).exists()


def test_the_sweep_parents_handler_only_sets_a_flag():
    from rl_cli.training import graceful_stop as signals

    signals.reset()
    stop = signals.GracefulStop().install()
    try:
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.05)
        os.kill(os.getpid(), signal.SIGTERM)  # repeated SIGTERMs (a forward after a group signal) change nothing
        assert stop.requested and signals.first_signal() == signal.SIGTERM
        inner = signals.GracefulStop().install()  # the loop's, installed after: it starts stopped
        assert inner.signum == signal.SIGTERM
        inner.uninstall()
    finally:
        stop.uninstall()
        signals.reset()
    assert sys.getrefcount(stop) > 0


@pytest.mark.parametrize("delay", [0.15, 0.3, 0.5])
def test_a_signal_while_rl_train_still_imports_is_one_line(delay, tmp_path):
    """SIGINT 0.1-0.5 s after start came while Python imported hydra: a KeyboardInterrupt traceback from the
    imports. The entry point (rl_cli/commands/launch.py) notes it from its first line, and the start-up stops with
    one."""
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    proc = subprocess.Popen([str(RL_TRAIN), *TINY, f"hydra.run.dir={tmp_path / 'run'}"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    time.sleep(delay)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    lines = [line for line in err.splitlines() if line.strip()]
    assert proc.returncode == 130 and "Traceback" not in err, err
    assert lines == ["stopped by SIGINT during start-up, before anything was written"], err


def test_the_other_commands_stop_after_their_imports_on_a_signal_noted_during_them(capsys):
    """rl-eval, rl-export and rl-report have nothing to save: a signal noted while they imported stops them with one
    line and 128 + its number, before they read anything."""
    from rl_cli.commands import launch
    from rl_cli.training import graceful_stop as signals

    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        signals.catch_early()
        assert signals.early_signal() is None
        os.kill(os.getpid(), signal.SIGTERM)  # noted, not acted on
        assert signals.early_signal() == signal.SIGTERM
        with pytest.raises(SystemExit) as stopped:
            launch._stop_if_noted("rl-report")
        assert stopped.value.code == 128 + signal.SIGTERM
        assert capsys.readouterr().err == "rl-report: stopped by SIGTERM during start-up\n"
    finally:
        signals._early = None
        for signum, handler in saved.items():
            signal.signal(signum, handler)

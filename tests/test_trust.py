"""What a user can trust: one run per directory, resume that never destroys, results that never overwrite each
other, and one line for every failure, through the real CLIs (in this process where a case is only a parse and a
check, as a subprocess where the process itself matters: exit codes, signals, locks, file-size limits)."""

from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from rl_cli.rundir.checkpoint import CHECKSUM_KEY, FORMAT, load
from rl_cli.rundir.directory import LOCK_NAME, RunDirLock, cut_csv

from .conftest import REPO, TINY, compose_cfg, eval_cli, export_cli, report_cli, train_cli

rl_train, rl_eval, rl_report = train_cli, eval_cli, report_cli


def one_error_line(result, needle: str, code: int | None = None) -> str:
    """The failure is a non-zero exit and exactly one line on stderr that starts with 'error: '."""
    assert result.returncode != 0, result.stdout[-2000:]
    if code is not None:
        assert result.returncode == code, (result.returncode, result.stderr)
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("error: ") and needle in lines[0], lines[0]
    assert "Traceback" not in result.stdout + result.stderr
    return lines[0]


def snapshot(run: Path) -> dict[str, bytes]:
    """Every file of a run directory (the lock aside) and its bytes."""
    return {str(p.relative_to(run)): p.read_bytes() for p in sorted(run.rglob("*"))
            if p.is_file() and p.name != LOCK_NAME}


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> Path:
    """One TINY run (checkpoints at 200 and 400) that the cases below copy or point at, never modify."""
    run = tmp_path_factory.mktemp("finished") / "run"
    result = rl_train(*TINY, f"hydra.run.dir={run}")
    assert result.returncode == 0, result.stderr
    return run


@pytest.fixture(scope="module")
def reference_600(tmp_path_factory) -> Path:
    """The uninterrupted TINY run to 600 steps: what every repaired or resumed run must equal."""
    run = tmp_path_factory.mktemp("ref600") / "run"
    result = rl_train(*TINY, "total_steps=600", f"hydra.run.dir={run}")
    assert result.returncode == 0, result.stderr
    return run


def copy_run(source: Path, target: Path) -> Path:
    subprocess.run(["cp", "-a", str(source), str(target)], check=True)
    return target


# --- 2. a run directory holds one run --------------------------------------------------------------------------


@pytest.mark.parametrize("change", ["seed=3", "algo=ddpg", "total_steps=600"])
def test_a_fresh_run_into_a_used_directory_is_refused_and_changes_nothing(change, finished_run, tmp_path):
    run = copy_run(finished_run, tmp_path / "run")
    before = snapshot(run)
    line = one_error_line(rl_train(*TINY, change, f"hydra.run.dir={run}"), "already holds a run", code=2)
    assert "resume=auto" in line
    assert snapshot(run) == before  # .hydra/config.yaml included: the refused run's config is not recorded


def test_a_directory_with_logs_but_no_checkpoint_is_refused_too(finished_run, tmp_path):
    run = copy_run(finished_run, tmp_path / "run")
    subprocess.run(["rm", "-r", str(run / "checkpoints")], check=True)
    before = snapshot(run)
    one_error_line(rl_train(*TINY, "seed=1", f"hydra.run.dir={run}"), "already holds a run (train.csv, eval.csv")
    assert snapshot(run) == before


def test_a_second_process_on_the_same_directory_is_refused_while_the_first_runs(tmp_path, reference_600):
    run = tmp_path / "run"
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    first = subprocess.Popen([str(Path(sys.executable).parent / "rl-train"), *TINY, "total_steps=600",
                              f"hydra.run.dir={run}"], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True)
    deadline = time.monotonic() + 120
    while not (run / "train.csv").exists():  # the first one holds the lock and writes
        assert first.poll() is None and time.monotonic() < deadline, first.communicate()
        time.sleep(0.05)
    for args in (["resume=auto"], []):  # in this process: the lock is tried well before the first run ends
        second = rl_train(*TINY, "total_steps=600", f"hydra.run.dir={run}", *args)
        one_error_line(second, f"is in use by another rl-train (pid {first.pid})", code=2)
    assert RunDirLock.held(run)  # what the benchmark queue probes before it starts a cell
    assert first.poll() is None  # the refusals came while the first run was still running
    assert first.wait(timeout=300) == 0, first.communicate()
    assert not RunDirLock.held(run)
    assert (run / "eval.csv").read_bytes() == (reference_600 / "eval.csv").read_bytes()


def test_a_finished_run_extended_by_resume_auto_is_the_uninterrupted_longer_run(finished_run, reference_600,
                                                                               tmp_path):
    """What the MuJoCo benchmark's segments rest on: a run that ended at its total_steps (400), continued with
    resume=auto and total_steps=600, gives the 600-step run's eval.csv byte for byte and its losses."""
    run = copy_run(finished_run, tmp_path / "run")
    result = rl_train(*TINY, "total_steps=600", "resume=auto", f"hydra.run.dir={run}")
    assert result.returncode == 0, result.stderr
    assert "resuming from" in result.stdout
    assert (run / "eval.csv").read_bytes() == (reference_600 / "eval.csv").read_bytes()
    ours, uninterrupted = ([line.split(",")[:6] for line in (r / "train.csv").read_text().splitlines()]
                           for r in (run, reference_600))
    assert ours == uninterrupted  # step, updates, episodes, return, length, the critic loss


def test_a_lock_left_by_a_dead_process_is_taken_over(tmp_path, reference_600):
    run = tmp_path / "run"
    run.mkdir()
    (run / LOCK_NAME).write_text("999999999\n")  # what a SIGKILLed owner leaves: its pid, no lock held
    assert not RunDirLock.held(run) and not RunDirLock.held(tmp_path / "never_made")
    result = rl_train(*TINY, "total_steps=600", f"hydra.run.dir={run}")
    assert result.returncode == 0, result.stderr
    assert "a previous rl-train (pid 999999999) ended without releasing" in result.stdout
    assert (run / "eval.csv").read_bytes() == (reference_600 / "eval.csv").read_bytes()
    assert (run / LOCK_NAME).read_text() == ""  # a clean end leaves no owner behind


# --- 3. resume never destroys ------------------------------------------------------------------------------------


@pytest.mark.parametrize(("change", "key"), [("algo=ddpg", "algo.n_critics"),
                                           ("env.id=MountainCarContinuous-v0", "env.id"), ("seed=4", "seed")])
def test_a_refused_resume_of_another_run_leaves_the_target_as_it_was(change, key, finished_run, tmp_path):
    """Refused for the change itself (the compatibility check names the key), into a fresh directory as into a
    used one: a used directory alone would be refused whatever the change."""
    target = tmp_path / "target"
    assert rl_train(*TINY, "seed=1", "total_steps=200", f"hydra.run.dir={target}").returncode == 0
    before = snapshot(target)
    needle = f"resume: the checkpoint was made with {key}="
    one_error_line(rl_train(*TINY, change, f"resume={finished_run}", f"hydra.run.dir={target}"), needle, code=2)
    assert snapshot(target) == before
    fresh = tmp_path / "fresh"
    one_error_line(rl_train(*TINY, change, f"resume={finished_run}", f"hydra.run.dir={fresh}"), needle, code=2)
    assert not (fresh / ".hydra").exists() and not (fresh / "checkpoints").exists()


def test_resuming_another_run_into_a_used_directory_is_refused_even_when_compatible(finished_run, tmp_path):
    target = copy_run(finished_run, tmp_path / "target")
    other = copy_run(finished_run, tmp_path / "other")
    before = snapshot(target)
    one_error_line(rl_train(*TINY, "total_steps=600", f"resume={other}", f"hydra.run.dir={target}"),
                   "already holds a run")
    assert snapshot(target) == before


def test_resume_of_another_run_into_a_new_directory_brings_its_logs(finished_run, reference_600, tmp_path):
    result = rl_train(*TINY, "total_steps=600", f"resume={finished_run}", f"hydra.run.dir={tmp_path / 'new'}")
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "new" / "eval.csv").read_bytes() == (reference_600 / "eval.csv").read_bytes()


def test_resuming_an_earlier_checkpoint_into_its_own_run_is_refused(finished_run, tmp_path):
    """The run went on past step 200 in this directory: continuing step 200 there would cut the later logs and leave
    the later checkpoints to win pruning and resume=auto. Branching into a new directory is what is offered."""
    run = copy_run(finished_run, tmp_path / "run")
    before = snapshot(run)
    earlier = run / "checkpoints" / "step_0000000200.pt"
    one_error_line(rl_train(*TINY, "total_steps=600", f"resume={earlier}", f"hydra.run.dir={run}"),
                   "is step 200, but this run directory already went on to step_0000000400.pt", code=2)
    assert snapshot(run) == before
    branch = rl_train(*TINY, "total_steps=400", f"resume={earlier}", f"hydra.run.dir={tmp_path / 'branch'}")
    assert branch.returncode == 0, branch.stderr
    assert (tmp_path / "branch" / "eval.csv").read_bytes() == (finished_run / "eval.csv").read_bytes()


def test_a_checkpoint_kept_outside_a_run_brings_no_other_directorys_logs(finished_run, reference_600, tmp_path):
    """A .pt copied into some folder has no run around it: the folder above is not taken for one."""
    kept = tmp_path / "kept"
    kept.mkdir()
    for name in ("step_0000000400.pt", "step_0000000400.buffer.pt"):
        (kept / name).write_bytes((finished_run / "checkpoints" / name).read_bytes())
    (tmp_path / "eval.csv").write_text("step,episodes,return_mean\n100,1,999.0\n")  # someone else's, beside it
    result = rl_train(*TINY, "total_steps=600", f"resume={kept / 'step_0000000400.pt'}",
                      f"hydra.run.dir={tmp_path / 'new'}")
    assert result.returncode == 0, result.stderr
    assert "no logs come with it: this run's logs start at step 400" in result.stdout
    header, *rows = (reference_600 / "eval.csv").read_text().splitlines(keepends=True)
    after_400 = [row for row in rows if int(row.split(",")[0]) > 400]
    assert (tmp_path / "new" / "eval.csv").read_text() == header + "".join(after_400)


def test_resume_auto_uses_a_valid_last_pt_when_the_step_files_are_gone(finished_run, reference_600, tmp_path):
    run = copy_run(finished_run, tmp_path / "run")
    for step_file in (run / "checkpoints").glob("step_*.pt"):
        if not step_file.name.endswith(".buffer.pt") or "0000000200" in step_file.name:
            step_file.unlink()
    result = rl_train(*TINY, "total_steps=600", "resume=auto", f"hydra.run.dir={run}")
    assert result.returncode == 0, result.stderr
    assert f"resuming from {run / 'checkpoints' / 'last.pt'} at step 400" in result.stdout
    assert (run / "eval.csv").read_bytes() == (reference_600 / "eval.csv").read_bytes()


def test_resume_auto_over_logs_without_a_checkpoint_starts_them_clean(finished_run, reference_600, tmp_path):
    """Killed after an evaluation but before its first checkpoint: rows are not doubled."""
    run = copy_run(finished_run, tmp_path / "run")
    subprocess.run(["rm", "-r", str(run / "checkpoints")], check=True)
    result = rl_train(*TINY, "total_steps=600", "resume=auto", f"hydra.run.dir={run}")
    assert result.returncode == 0, result.stderr
    assert "starting from step 0, and its old logs (train.csv, eval.csv, tb/) start clean" in result.stdout
    assert (run / "eval.csv").read_bytes() == (reference_600 / "eval.csv").read_bytes()
    assert len(list((run / "tb").glob("events.out.tfevents.*"))) == 1


@pytest.mark.parametrize("tail", ["600,3,-139", "garbage without a newline", "600,3\n", "\x00\x00\x00"])
def test_a_torn_last_csv_row_is_cut_not_appended_to(tail, finished_run, reference_600, tmp_path):
    run = copy_run(finished_run, tmp_path / "run")
    for name in ("eval.csv", "train.csv"):
        with open(run / name, "a") as handle:
            handle.write(tail)
    result = rl_train(*TINY, "total_steps=600", "resume=auto", f"hydra.run.dir={run}")
    assert result.returncode == 0, result.stderr
    assert (run / "eval.csv").read_bytes() == (reference_600 / "eval.csv").read_bytes()
    steps = [line.split(",")[0] for line in (run / "train.csv").read_text().splitlines()[1:]]
    assert steps == [str(s) for s in range(100, 700, 100)]


def test_cut_csv_keeps_complete_rows_up_to_the_step(tmp_path):
    path = tmp_path / "log.csv"
    path.write_text("step,x\n100,1\n200,2\n300,3\n400,4")
    assert cut_csv(path, 300) == 1 and path.read_text() == "step,x\n100,1\n200,2\n300,3\n"
    path.write_text("step,x\n100,1\n2x0,2\n300,3\n")
    assert cut_csv(path, 300) == 1 and path.read_text() == "step,x\n100,1\n300,3\n"  # the bad row set aside
    assert (tmp_path / "log.csv.damaged").read_text() == "2x0,2\n"
    path.write_text("step,x\n100,1\n200\n")
    assert cut_csv(path, 300) == 1 and path.read_text() == "step,x\n100,1\n"


def test_temp_files_left_by_a_kill_are_cleaned_on_the_next_start(finished_run, tmp_path):
    """...but not the temp file of an rl-eval still writing into the run's eval/ folder (it holds no lock)."""
    run = copy_run(finished_run, tmp_path / "run")
    ckpts = run / "checkpoints"
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    leftovers = [ckpts / ".step_0000000600.pt.k3j2.tmp", ckpts / ".last.pt.1234.tmp",
                 ckpts / "step_0000000600.buffer.pt", run / "eval" / ".last_step400_2ep_seed10000.json.partial",
                 run / "eval" / f".last_step600_2ep_seed10000.json.{dead.stdout.strip()}.partial",
                 run / "eval" / f".last_step600_2ep_seed10000.mp4.{dead.stdout.strip()}.partial.mp4"]
    writer = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
    try:
        being_written = run / "eval" / f".best_step500_10ep_seed10000.mp4.{writer.pid}.partial.mp4"
        for path in [*leftovers, being_written]:
            path.parent.mkdir(exist_ok=True)
            path.write_bytes(b"half")
        result = rl_train(*TINY, "total_steps=600", "resume=auto", f"hydra.run.dir={run}")
    finally:
        writer.kill()
        writer.wait()
    assert result.returncode == 0, result.stderr
    assert not [p for p in leftovers if p.exists() and p.read_bytes() == b"half"]
    assert being_written.read_bytes() == b"half"
    # the orphan buffer file was removed, then the resumed run wrote its own step 600 (and its buffer)
    assert load(ckpts / "step_0000000600.pt")["buffer_file"] == "step_0000000600.buffer.pt"
    assert load(ckpts / "step_0000000600.buffer.pt")["size"] > 600


# --- checkpoints: structure, disk full, second Ctrl-C ------------------------------------------------------------


@pytest.mark.parametrize("damage", ["no agent", "agent a list", "no config", "counters without step",
                                    "actor missing", "actor of another shape"])
def test_a_tagged_checkpoint_with_the_wrong_structure_is_one_line(damage, finished_run, tmp_path):
    state = load(finished_run / "checkpoints" / "last.pt")
    if damage == "no agent":
        del state["agent"]
    elif damage == "agent a list":
        state["agent"] = [1, 2]
    elif damage == "no config":
        del state["config"]
    elif damage == "counters without step":
        state["counters"] = {}
    elif damage == "actor missing":
        del state["agent"]["actor"]
    else:
        state["agent"]["actor"]["out.weight"] = torch.zeros(7, 7)
    bad = tmp_path / "bad.pt"
    state.pop(CHECKSUM_KEY)  # the structure checks, on a file whose checksum does not speak (an older one has none)
    torch.save({**state, "has_buffer": False}, bad)
    assert state.get("format") == FORMAT
    target = tmp_path / "new"
    one_error_line(rl_train(*TINY, f"resume={bad}", f"hydra.run.dir={target}"), str(bad), code=2)
    assert not (target / "eval.csv").exists() and not (target / "checkpoints").exists()
    one_error_line(rl_eval(f"checkpoint={bad}"), str(bad) if "actor" not in damage else "does not fit")


def test_checkpoints_get_the_mode_the_umask_gives_like_every_other_file(tmp_path):
    """Written through a temp file and renamed, checkpoints had mkstemp's 0600 (unreadable to the user's group
    on a shared machine) while the logs beside them had the umask's mode."""
    old = os.umask(0o027)
    try:
        assert rl_train(*TINY, f"hydra.run.dir={tmp_path / 'run'}").returncode == 0
    finally:
        os.umask(old)
    modes = {p.name: p.stat().st_mode & 0o777 for p in (tmp_path / "run" / "checkpoints").iterdir()}
    assert set(modes) >= {"last.pt", "best.pt", "step_0000000400.pt", "step_0000000400.buffer.pt"}
    assert set(modes.values()) == {0o640} and (tmp_path / "run" / "eval.csv").stat().st_mode & 0o777 == 0o640


def test_disk_full_during_a_checkpoint_keeps_the_previous_one_valid(finished_run, tmp_path):
    run = copy_run(finished_run, tmp_path / "run")
    before = {p.name: p.read_bytes() for p in (run / "checkpoints").iterdir()}
    limit = 2_500_000  # bytes per file: the CSVs and best.pt fit, a full step checkpoint (~3.3 MB) does not

    def file_size_limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    result = subprocess.run([str(Path(sys.executable).parent / "rl-train"), *TINY, "total_steps=600", "resume=auto",
                             f"hydra.run.dir={run}"], env=env, capture_output=True, text=True, timeout=300,
                            preexec_fn=file_size_limit)
    line = one_error_line(result, "cannot write", code=1)
    assert "step_0000000600.pt" in line and "previous checkpoint is kept" in line
    after = {p.name: p.read_bytes() for p in (run / "checkpoints").iterdir() if p.name != "best.pt"}
    assert after == {k: v for k, v in before.items() if k != "best.pt"}  # no new file, half or whole
    assert load(run / "checkpoints" / "last.pt")["counters"]["step"] == 400


def _limited(limit: int):
    def file_size_limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return file_size_limit


# make test only (12 CPU s of make test-fast's 365): test-fast keeps the full disk under a checkpoint's write
@pytest.mark.slow
def test_a_full_disk_under_rl_report_and_rl_export_names_the_file_and_the_retry_works(finished_run, tmp_path):
    """A write cut short by a full disk (here a 20 kB limit per file: the tables fit, the PNGs and the policy do
    not): one line naming the file, no file cut short or temp file left, and the same command afterwards works."""
    sweep = tmp_path / "sweep"
    copy_run(finished_run, tmp_path / "run")
    sweep.mkdir()
    (tmp_path / "run").rename(sweep / "run")
    bindir = Path(sys.executable).parent
    report = [str(bindir / "rl-report"), str(sweep)]
    export = [str(bindir / "rl-export"), f"run={sweep / 'run'}", "format=torchscript", f"out={tmp_path / 'p.pt'}"]
    # matplotlib's font cache is built before the limit, as on any machine where it has run once: building it under
    # the limit adds two lines about that cache to stderr (seen on a fresh machine)
    env = {**os.environ, "MPLCONFIGDIR": str(tmp_path / "matplotlib")}
    subprocess.run([sys.executable, "-c", "import matplotlib.font_manager"], env=env, check=True, timeout=300)
    for command, target in ((report, sweep / "curves.png"), (export, tmp_path / "p.pt")):
        result = subprocess.run(command, capture_output=True, text=True, timeout=300, env=env,
                                preexec_fn=_limited(20_000))
        line = one_error_line(result, f"cannot write {target}: File too large", code=1)
        assert not target.exists() and not list(target.parent.glob(f".{target.name}*")), line
    assert sorted(p.name for p in sweep.iterdir()) == ["run"]  # nothing cut short: the retry is not refused
    (sweep / "curves.png").write_bytes(b"")  # as an older rl-report cut short left it: empty, so replaceable
    # the retries, without a limit, through the same entries in this process
    for entry, command, target in ((report_cli, report, sweep / "curves.png"), (export_cli, export, tmp_path / "p.pt")):
        retry = entry(*command[1:])
        assert retry.returncode == 0 and target.stat().st_size > 20_000, retry.stderr


def _temp_files(directory: Path) -> list[str]:
    try:
        return [name for name in os.listdir(directory) if name.startswith(".")]
    except FileNotFoundError:
        return []


@pytest.mark.slow
def test_a_second_ctrl_c_during_the_final_checkpoint_leaves_only_complete_files(tmp_path):
    """The second SIGINT is sent once the stop's checkpoint write is seen under way (its temp file is there), and
    the exit line says that it came inside the write: a test that no longer hit the write would fail, not pass."""
    run = tmp_path / "run"
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    # a Hopper buffer of 10000 rows makes the stop's write last long enough to be seen (milliseconds)
    args = [*TINY, "env=hopper", "total_steps=100000", "learning_starts=20000", "checkpoint.every=10000",
            "eval.every=100000", f"hydra.run.dir={run}"]
    proc = subprocess.Popen([str(Path(sys.executable).parent / "rl-train"), *args], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    checkpoints = run / "checkpoints"
    deadline = time.monotonic() + 180
    while not (checkpoints / "step_0000010000.pt").exists():
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.02)
    while _temp_files(checkpoints):  # the periodic write's own temp files
        time.sleep(0.001)
    proc.send_signal(signal.SIGINT)
    while not _temp_files(checkpoints):  # the stop's write has begun
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert lines == ["stopped by a second Ctrl-C, which came during a checkpoint write and waited for it to be "
                     "complete; the checkpoints written are complete (resume=auto)"], err
    assert not _temp_files(checkpoints)
    last = load(checkpoints / "last.pt")
    step = last["counters"]["step"]
    assert step >= 10000  # the stop's own checkpoint, whole (at 10000 itself when the first SIGINT came in that step)
    resumed = rl_train(*args, f"total_steps={step + 200}", "resume=auto")
    assert resumed.returncode == 0, resumed.stderr


# --- 4. results never overwrite unrelated results -----------------------------------------------------------------


def test_rl_eval_names_say_what_was_scored(finished_run, tmp_path):
    a = copy_run(finished_run, tmp_path / "A")
    b = tmp_path / "B"
    assert rl_train(*TINY, "seed=7", f"hydra.run.dir={b}").returncode == 0
    own = rl_eval(f"run={a}", "episodes=1")
    assert own.returncode == 0, own.stderr
    own_json = a / "eval" / "last_step400_1ep_seed10000.json"
    own_bytes = own_json.read_bytes()
    other = rl_eval(f"run={a}", f"checkpoint={b / 'checkpoints' / 'last.pt'}", "episodes=1")
    assert other.returncode == 0, other.stderr
    assert own_json.read_bytes() == own_bytes
    (named,) = (a / "eval").glob("B-*_last_step400_1ep_seed10007.json")  # B's name and a hash of its path
    scored = json.loads(named.read_text())
    assert scored["checkpoint"] == str(b / "checkpoints" / "last.pt")
    older = rl_eval(f"run={a}", "checkpoint=checkpoints/step_0000000200.pt", "episodes=1")
    assert older.returncode == 0 and (a / "eval" / "step_0000000200_step200_1ep_seed10000.json").exists()


def _strict_json(text: str) -> object:
    def refuse(constant: str) -> None:
        raise ValueError(f"bare {constant} in JSON")

    return json.loads(text, parse_constant=refuse)


def test_rl_eval_json_stays_valid_json_when_returns_are_not_finite(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(REPO))  # tests.unbounded_env
    run = tmp_path / "run"
    result = rl_train(*TINY, "env.id=tests.unbounded_env:NanReward-v0", f"hydra.run.dir={run}")
    # gymnasium's env checker warns about the NaN reward (a real warning); the failure itself is the last line
    assert result.returncode == 3 and "Traceback" not in result.stderr
    assert result.stderr.strip().splitlines()[-1].startswith("error: training diverged at step")
    # the diverged state's policy is NaN: refused (rl-export refuses it too); the step-200 policy is finite and the
    # env's NaN returns must still give strict JSON
    diverged = run / "checkpoints" / "diverged.pt"
    one_error_line(rl_eval(f"checkpoint={diverged}", "episodes=1", f"out={tmp_path / 'x.json'}"),
                   f"checkpoint {diverged} holds a policy with non-finite weights", code=2)
    evaluated = rl_eval(f"checkpoint={run / 'checkpoints' / 'step_0000000200.pt'}", "episodes=1",
                        f"out={tmp_path / 'scores.json'}")
    assert evaluated.returncode == 0, evaluated.stderr
    report = _strict_json((tmp_path / "scores.json").read_text())
    assert report["return_mean"] is None and report["returns"] == [None]


def test_rl_report_skips_a_torn_row_and_leaves_out_a_run_with_mixed_rows(finished_run, tmp_path):
    torn = copy_run(finished_run, tmp_path / "torn")
    mixed = copy_run(finished_run, tmp_path / "mixed")
    clean = copy_run(finished_run, tmp_path / "clean")
    config = clean / ".hydra" / "config.yaml"  # another seed's run: a copy of the same seed would count once
    assert "\nseed: 0\n" in config.read_text()
    config.write_text(config.read_text().replace("\nseed: 0\n", "\nseed: 1\n"))
    (torn / "eval.csv").write_text((torn / "eval.csv").read_text() + "600,3,-99")
    rows = (mixed / "eval.csv").read_text().splitlines(keepends=True)
    (mixed / "eval.csv").write_text("".join(rows + rows[1:]))  # two seeds' rows in one file
    out = tmp_path / "report"
    result = rl_report(str(torn), str(mixed), str(clean), "--out", str(out))
    assert result.returncode == 0, result.stderr
    assert "torn last row" in result.stderr and "rows of two runs in one eval.csv, left out" in result.stderr
    table = (out / "report.csv").read_text()
    assert ",2,400,400," in table  # two runs (torn and clean), both ending at 400: the torn 600 row is no data


# --- 5. every user-facing failure is one line ---------------------------------------------------------------------

FLOAT_KEYS = ["algo.gamma", "algo.tau", "algo.lr_actor", "algo.lr_critic", "algo.critic_weight_decay",
              "algo.target_noise", "algo.target_noise_clip", "algo.utd", "algo.obs_norm_clip", "algo.reward_scale",
              "algo.grad_clip_norm", "noise.sigma"]


@pytest.mark.parametrize("value", ["inf", "-inf", "nan"])
@pytest.mark.parametrize("key", FLOAT_KEYS)
def test_every_float_key_must_be_finite(key, value, tmp_path):
    one_error_line(rl_train(*TINY, f"{key}={value}", f"hydra.run.dir={tmp_path / 'run'}"),
                   f"{key}={value} is not allowed: must be a finite number", code=2)
    assert not (tmp_path / "run" / ".hydra").exists()


TRAIN_CASES = [
    # (overrides, text the line must contain); every case leaves no log, checkpoint or .hydra record
    (["seed=-1"], "seed=-1 is not allowed: must be an integer in [0, 4294967295]"),
    (["seed=4294967296"], "seed=4294967296"),
    (["~env"], "env: no env is selected"),
    (["~noise"], "noise: no noise is selected"),
    (["~network"], "network: no network is selected"),
    (["algo.buffer_size=9000000000"], "algo.buffer_size=9000000000 needs"),
    (["+env.kwargs.foo=1"], "env.kwargs={'foo': 1} rejected by Pendulum-v1"),
    (["+env.kwargs.g=abc"], "with env.kwargs={'g': 'abc'} fails on its first step"),
    (["env.kwargs.foo=1"], "To append to your config use +env.kwargs.foo=1"),
    (["env.id=no_such_module:Task-v0"], "module 'no_such_module' cannot be imported"),
    (["env.id=tests.unbounded_env:Endless-v0"], "has no time limit"),
    (["algo.critic_weight_decay=-1"], "algo.critic_weight_decay"),
    (["noise=ou", "noise.theta=0"], "noise.theta"),
    (["eval.video_size=8"], "eval.video_size"),
    (["resume=/no/such/run"], "no such file or directory"),
]


@pytest.mark.parametrize("args,needle", TRAIN_CASES, ids=[" ".join(a) for a, _ in TRAIN_CASES])
def test_rl_train_mistakes_are_one_line_and_write_nothing(args, needle, tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(REPO))  # tests.unbounded_env
    run = tmp_path / "run"
    one_error_line(rl_train(*TINY, *args, f"hydra.run.dir={run}"), needle)
    assert not [p for p in run.rglob("*") if p.name not in ("train.log", LOCK_NAME)] if run.exists() else True


def test_an_output_directory_that_cannot_be_made_is_one_line(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    one_error_line(rl_train(*TINY, f"hydra.run.dir={blocker / 'run'}"), str(blocker))
    one_error_line(rl_train(*TINY, "hydra.run.dir=/proc/rl_cli_cannot_be_here"), "rl_cli_cannot_be_here")


def test_the_sweep_dir_that_cannot_be_made_is_one_line(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    one_error_line(rl_train("-m", *TINY, "seed=0,1", f"hydra.sweep.dir={blocker / 'sweep'}"), str(blocker))


EVAL_CASES = [
    (["device=tpu"], "device='tpu' is not allowed"),
    (["seed=-5"], "seed=-5 is not allowed"),
    (["seed=99999999999"], "seed=99999999999 is not allowed"),
    (["out=DIR"], "is a directory"),
    (["out=FILE/scores.json"], "is a file, not a directory"),
    (["checkpoint=checkpoints/nope.pt"], "no such file"),
]


@pytest.mark.parametrize("args,needle", EVAL_CASES, ids=[" ".join(a) for a, _ in EVAL_CASES])
def test_rl_eval_mistakes_are_one_line(args, needle, finished_run, tmp_path):
    (tmp_path / "FILE").write_text("")
    args = [a.replace("DIR", str(tmp_path)).replace("FILE", str(tmp_path / "FILE")) for a in args]
    before = snapshot(finished_run)
    one_error_line(rl_eval(f"run={finished_run}", *args), needle, code=2)
    assert snapshot(finished_run) == before


def test_rl_report_mistakes_are_one_line(finished_run, tmp_path):
    (tmp_path / "FILE").write_text("")
    one_error_line(rl_report(str(finished_run), "--out", str(tmp_path / "FILE")), "is a file, not a directory", 2)
    one_error_line(rl_report(str(finished_run), "--out", str(tmp_path / "FILE" / "x")), "is a file", 2)
    broken = copy_run(finished_run, tmp_path / "broken")
    (broken / ".hydra" / "overrides.yaml").write_text("- seed=0\n  bad: [indent\n")
    one_error_line(rl_report(str(broken), "--out", str(tmp_path / "r")), "overrides.yaml: cannot be read", 2)
    (broken / ".hydra" / "overrides.yaml").write_text("seed: 0\n")
    one_error_line(rl_report(str(broken), "--out", str(tmp_path / "r")), "should hold a list of overrides", 2)
    (broken / ".hydra" / "config.yaml").write_text("- just\n- a list\n")
    one_error_line(rl_report(str(broken), "--out", str(tmp_path / "r")), "config.yaml: should hold a config", 2)


# --- 6. small correctness fixes -------------------------------------------------------------------------------


def test_the_buffer_file_holds_only_the_filled_rows(tmp_path):
    import numpy as np

    from rl_cli.replay.buffer import ReplayBuffer

    buffer = ReplayBuffer(200_000, 17, 6)
    sizes = []
    for rows in (10, 1000, 5000):
        while buffer.size < rows:
            buffer.add(np.zeros((1, 17)), np.zeros((1, 6)), np.zeros(1), np.zeros(1, bool), np.zeros(1, bool), None)
        torch.save(buffer.state_dict(), tmp_path / f"{rows}.pt")
        sizes.append((tmp_path / f"{rows}.pt").stat().st_size)
    per_row = ReplayBuffer.estimate_bytes(1, 17, 6)
    assert sizes[0] < 20_000 < sizes[1] < sizes[2]  # grows with the fill
    assert sizes[2] < 5000 * per_row * 1.1 < buffer.nbytes() / 10  # never the whole preallocated storage


def test_a_noise_is_named_never_given_as_code():
    """Components are built by name (noise.kind): a class path, or a key the option does not have, is refused."""
    from omegaconf import open_dict

    from rl_cli.config.schema import upgrade_saved_config, validate
    from rl_cli.errors import ConfigError

    cfg = compose_cfg(["noise=gaussian"])
    with open_dict(cfg.noise):
        cfg.noise.kind = "os.system"
    with pytest.raises(ConfigError, match=r"^noise\.kind='os\.system' is not allowed: must be one of gaussian, ou, "):
        validate(cfg)
    cfg = compose_cfg(["noise=gaussian"])
    with open_dict(cfg.noise):
        cfg.noise._args_ = ["true"]
    with pytest.raises(ConfigError, match=r"^noise\._args_: noise=gaussian has no such key"):
        validate(cfg)
    # an old saved config's class path maps to its name; any other path stays a name no noise has
    old = {"noise": {"_target_": "rl_cli.noise.OrnsteinUhlenbeckNoise", "sigma": 0.2}, "algo": {"name": "td3"}}
    assert upgrade_saved_config(old)["noise"] == {"kind": "ou", "sigma": 0.2}
    assert upgrade_saved_config({"noise": {"_target_": "os.system"}})["noise"] == {"kind": "os.system"}


# --- damage to a checkpoint is detected, whatever its kind, and skipped (issue 43) -------------------------------


def _overwrite_actor_floats(checkpoint: Path, count: int = 16) -> None:
    """Overwrite ``count`` floats of the actor's first weight matrix in place: the file still loads."""
    weight = next(v for k, v in load(checkpoint)["agent"]["actor"].items() if k.endswith("weight"))
    data = checkpoint.read_bytes()
    at = data.find(weight.flatten()[:count].numpy().tobytes())
    assert at > 0, "the actor's bytes are stored as they are"
    patched = data[:at] + torch.full((count,), 0.123).numpy().tobytes() + data[at + 4 * count:]
    checkpoint.write_bytes(patched)
    assert not torch.equal(load(checkpoint)["agent"]["actor"][next(k for k in load(checkpoint)["agent"]["actor"]
                                                                 if k.endswith("weight"))], weight)


def test_floats_overwritten_in_a_checkpoint_are_damage_everywhere(finished_run, reference_600, tmp_path):
    """16 floats of the actor overwritten in place once passed rl-export's own check, gave rl-eval another score
    and resumed without a word: the checksum written with every checkpoint is checked at every load."""
    run = copy_run(finished_run, tmp_path / "run")
    newest = run / "checkpoints" / "step_0000000400.pt"
    _overwrite_actor_floats(newest)
    bindir = Path(sys.executable).parent
    for command in (["rl-eval", f"checkpoint={newest}", "episodes=1", f"out={tmp_path / 'e.json'}"],
                    ["rl-export", f"checkpoint={newest}", "format=torchscript", f"out={tmp_path / 'p.pt'}"]):
        result = subprocess.run([str(bindir / command[0]), *command[1:]], capture_output=True, text=True, timeout=300)
        one_error_line(result, f"checkpoint {newest} is damaged: its contents do not match the checksum", code=2)
    assert not (tmp_path / "e.json").exists() and not (tmp_path / "p.pt").exists()
    result = rl_train(*TINY, "total_steps=600", "resume=auto", f"hydra.run.dir={run}")
    assert result.returncode == 0, result.stderr
    warned = [line for line in result.stderr.splitlines() if line.startswith("warning:")]
    assert len(warned) == 1 and f"{newest} is damaged" in warned[0] and "trying an older checkpoint" in warned[0]
    assert "resuming from" in result.stdout and "step_0000000200.pt" in result.stdout
    assert (run / "eval.csv").read_bytes() == (reference_600 / "eval.csv").read_bytes()


def test_a_damaged_replay_buffer_file_falls_back_too(finished_run, tmp_path):
    run = copy_run(finished_run, tmp_path / "run")
    buffer_file = run / "checkpoints" / "step_0000000400.buffer.pt"
    state = load(buffer_file)
    data = buffer_file.read_bytes()
    at = data.find(state["rew"][:8].numpy().tobytes())
    assert at > 0
    buffer_file.write_bytes(data[:at] + bytes(32) + data[at + 32:])
    result = rl_train(*TINY, "total_steps=600", "resume=auto", f"hydra.run.dir={run}")
    assert result.returncode == 0, result.stderr
    assert f"replay buffer {buffer_file} is damaged" in result.stderr and "step_0000000200.pt" in result.stdout


# make test only (make test-fast keeps the checksum cases and the damaged checkpoints above)
@pytest.mark.slow
def test_a_policy_with_non_finite_weights_is_refused_by_rl_eval_as_by_rl_export(finished_run, tmp_path):
    """A checkpoint whose actor is NaN (written whole, with a matching checksum): rl-eval scored it with exit 0."""
    from rl_cli.rundir.checkpoint import save_atomic

    state = load(finished_run / "checkpoints" / "best.pt")
    state.pop("rl_cli_checksum", None)
    name = next(k for k in state["agent"]["actor"] if k.endswith("weight"))
    state["agent"]["actor"][name] = torch.full_like(state["agent"]["actor"][name], float("nan"))
    nan = tmp_path / "nan.pt"
    save_atomic(state, nan)
    bindir = Path(sys.executable).parent
    for command in (["rl-eval", f"checkpoint={nan}", "episodes=1", f"out={tmp_path / 'e.json'}"],
                    ["rl-export", f"checkpoint={nan}", "format=torchscript", f"out={tmp_path / 'p.pt'}"]):
        result = subprocess.run([str(bindir / command[0]), *command[1:]], capture_output=True, text=True, timeout=300)
        one_error_line(result, f"checkpoint {nan} holds a policy with non-finite weights", code=2)

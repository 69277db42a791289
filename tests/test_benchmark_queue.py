"""The MuJoCo benchmark queue (benchmarks/mujoco/run.py): planning by minutes in queue order, and collecting that
adds records without ever dropping one, with tables built from the records alone."""

from __future__ import annotations

import contextlib
import importlib.util
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from .conftest import REPO

SPEC = importlib.util.spec_from_file_location("bench_run", REPO / "benchmarks" / "mujoco" / "run.py")
run = sys.modules.setdefault("bench_run", importlib.util.module_from_spec(SPEC))  # dataclasses look it up there
SPEC.loader.exec_module(run)


@pytest.fixture
def bench(tmp_path, monkeypatch):
    """run.py's paths moved under tmp_path, with two recorded cells copied from the committed records."""
    records = tmp_path / "results" / "runs"
    records.mkdir(parents=True)
    for name in ("td3_Hopper-v5_seed0.csv", "td3_Hopper-v5_seed1.csv"):
        shutil.copyfile(run.RECORDS / name, records / name)
    monkeypatch.setattr(run, "RESULTS", tmp_path / "results")
    monkeypatch.setattr(run, "RECORDS", records)
    monkeypatch.setattr(run, "LEDGER", tmp_path / "results" / "runs.csv")
    monkeypatch.setattr(run, "SWEEP", tmp_path / "sweep")
    return tmp_path


def cells(*rows: tuple[str, str, int, float]) -> list:
    return [run.Cell(algo, algo, env, seed, (), minutes) for algo, env, seed, minutes in rows]


def test_the_committed_queue_reads_and_names_every_cell_once():
    queue = run.read_queue()
    labels = [c.label() for c in queue]
    assert len(labels) == len(set(labels)) >= 37
    assert labels[10] == "sac HalfCheetah-v5 seed 0"  # SAC first after the recorded TD3/DDPG cells
    assert all(c.record.parent == run.RECORDS for c in queue)


def test_pending_skips_recorded_cells(bench):
    queue = cells(("td3", "hopper", 0, 40), ("td3", "hopper", 1, 40), ("td3", "hopper", 2, 40))
    assert [c.seed for c in run.pending(queue)] == [2]


def test_plan_keeps_queue_order_and_the_minutes(bench):
    queue = cells(("sac", "hopper", 0, 70), ("sac", "hopper", 1, 70), ("td3", "ant", 0, 50), ("td3", "ant", 1, 30))
    # td3 Ant seed 0 (50 min) does not fit in the 30 left beside sac Hopper seed 0: its first 100k (17 min) does
    assert [[c.label() for c in slot] for slot in run.plan(queue, 100, 2, {})] == [
        ["sac Hopper-v5 seed 0", "td3 Ant-v5 seed 0 (to step 100000)"], ["sac Hopper-v5 seed 1", "td3 Ant-v5 seed 1"]]
    assert run.plan(queue, 5, 2, {}) == []  # not even a first segment fits
    # a continued run needs only what is left after its checkpoint
    checkpoints = bench / "sweep" / "sac" / "hopper_seed0" / "checkpoints"
    checkpoints.mkdir(parents=True)
    (checkpoints / "step_0000270000.pt").write_bytes(b"")
    assert [c.label() for c in run.plan(queue[:1], 10, 1, {})[0]] == ["sac Hopper-v5 seed 0"]


def test_whole_only_leaves_a_cell_that_would_stop_at_a_segment_and_only_keeps_those_names(bench, monkeypatch):
    """With ``--whole`` the 50-minute td3 Ant seed 0 that plan cuts to its first 100k in 30 minutes is left and
    the 30-minute seed 1 after it goes instead; ``--only`` keeps the queue order among the names it gives and
    names the queue's names when one is not among them."""
    queue = cells(("sac", "hopper", 0, 70), ("sac", "hopper", 1, 70), ("td3", "ant", 0, 50), ("td3", "ant", 1, 30))
    assert [[c.label() for c in slot] for slot in run.plan(queue, 100, 2, {}, whole_only=True)] == [
        ["sac Hopper-v5 seed 0", "td3 Ant-v5 seed 1"], ["sac Hopper-v5 seed 1"]]
    assert run.fitting(queue[2], 30, {}, whole_only=True) is None and run.fitting(queue[2], 30, {}).until == 100_000
    assert [c.label() for c in run.pending(queue, only=("td3",))] == ["td3 Ant-v5 seed 0", "td3 Ant-v5 seed 1"]
    monkeypatch.setattr(run, "read_queue", lambda: queue)
    assert run.queue_names("td3,sac") == ("td3", "sac")
    with pytest.raises(run.QueueError, match=r"no queue cell is named td7 \(the names: sac, td3\)"):
        run.queue_names("td3,td7")


def test_queue_guesses_follow_this_cpu_kinds_recorded_runs(bench, monkeypatch):
    """A CPU kind that ran the queue's SAC HalfCheetah guess (70 min) in 84 min scales every other guess by 1.2;
    runs recorded on another host do not count."""
    monkeypatch.setattr(run, "host_name", lambda: "vm (SomeCPU-AVX2)")
    ledger = {"a": {"name": "sac", "env_id": "HalfCheetah-v5", "seed": "1", "host": "vm (SomeCPU-AVX2)",
                    "wall_s": "5040", "steps": "300000"},
              "b": {"name": "td3", "env_id": "HalfCheetah-v5", "seed": "0", "host": "vm (OtherCPU-AVX512)",
                    "wall_s": "600", "steps": "300000"}}
    hopper = cells(("sac", "hopper", 0, 70))[0]
    minutes, source = run.estimated_minutes(hopper, ledger)
    assert minutes == pytest.approx(84.0) and source == "queue guess x1.20 (1 run(s) on this CPU kind)"
    assert run.estimated_minutes(hopper, {"b": ledger["b"]}) == (70.0, "queue guess")


def test_collect_without_local_runs_keeps_every_record_and_reports_them(bench):
    queue = cells(("td3", "hopper", 0, 40), ("td3", "hopper", 1, 40), ("sac", "hopper", 0, 70))
    before = {p.name: p.read_bytes() for p in run.RECORDS.iterdir()}
    assert run.collect_local(queue) == []
    assert {p.name: p.read_bytes() for p in run.RECORDS.iterdir()} == before
    runs = run.recorded_runs(queue)
    assert [(r.algo, r.seed) for r in runs] == [("td3", 0), ("td3", 1)]
    matrix, detail = run.tables(runs, queue)
    hopper = next(line for line in matrix.splitlines() if line.startswith("| Hopper-v5"))
    finals = [r.final_return for r in runs]
    assert f"{sum(finals) / 2:.0f} [" in hopper and "(n=2)" in hopper and "| 2410 |" in hopper
    assert "sac" in matrix.splitlines()[0] and "| - |" in hopper  # SAC not recorded yet
    assert "td3 | 2 |" in detail


def test_pauses_are_left_out_of_the_measured_rate_and_the_running_time(bench, monkeypatch):
    """A run of 10 s per 1000 steps that spent 300 s stopped by --pause is measured at 10 s per 1000 steps, and its
    ledger row keeps the wall time and adds the running time without the pause; a recorded running time (else the
    wall time) feeds the estimates."""
    cell = cells(("sac", "hopper", 1, 70))[0]
    cell.run_dir.mkdir(parents=True)
    start = 1_700_000_000.0
    stamp = run.time.strftime(run.STAMP, run.time.localtime(start))
    end = run.time.strftime(run.STAMP, run.time.localtime(start + 900))
    (cell.run_dir / "benchmark.json").write_text(run.json.dumps(
        {"segments": [{"commit": "abc", "started": stamp, "ended": end, "wall_s": 900}]}))
    # steps 31k..90k at 10 s per 1000 steps, and the pause between the rows at 60k and 61k
    rows = ["step,sps,time_s"]
    for step in range(31_000, 91_000, 1000):
        rows.append(f"{step},100,{(step - 31_000) / 100 + (300 if step > 60_000 else 0):.1f}")
    (cell.run_dir / "train.csv").write_text("\n".join(rows) + "\n")
    assert run.learning_seconds_per_step(cell.run_dir) == pytest.approx(890 / 59_000)  # no pause noted yet
    for event, at in (("pause", start + 290), ("unpause", start + 590)):
        with monkeypatch.context() as clock:
            clock.setattr(run.time, "time", lambda at=at: at)
            run.note_pause(event)  # what --pause and --unpause write
    assert run.learning_seconds_per_step(cell.run_dir) == pytest.approx(0.01)
    assert run.paused_seconds(start, start + 400) == pytest.approx(110)  # the overlap only
    finished = SimpleNamespace(last_step=300_000, final_return=1.0)  # what ledger_row reads of rl_cli's run record
    row = run.ledger_row(cell, finished)
    assert (row["wall_s"], row["running_s"]) == ("900", "600")
    assert run.running_seconds({"wall_s": "900", "running_s": ""}) == 900
    (cell.run_dir / "train.csv").unlink()  # no local rate now: the estimate comes from the recorded running time
    assert run.estimated_minutes(cell, {"r": row}) == (pytest.approx(10.0), "recorded running time of 1 run(s)")


def test_a_job_that_finishes_early_takes_the_next_cell_that_still_fits(bench, monkeypatch):
    """Planned for 100 min at the queue's guesses, two jobs get A and B, and C (60 min) its first 200k steps in
    the 40 min after A; D (150 min) fits nowhere in the plan, but the runs end at once here, so a job then takes
    D's first 100k in the time left (200k would need all of it), once; E, whose run directory another rl-train
    holds, and F, a finished local run not yet collected, are skipped by the plan and by the jobs."""
    from rl_cli.rundir.directory import RunDirLock

    queue = cells(("td3", "ant", 0, 60), ("td3", "ant", 1, 60), ("td3", "ant", 2, 60), ("sac", "ant", 0, 150),
                  ("sac", "hopper", 0, 10), ("sac", "hopper", 1, 10))
    (queue[5].run_dir / "checkpoints").mkdir(parents=True)
    (queue[5].run_dir / "checkpoints" / "step_0000300000.pt").write_bytes(b"")
    monkeypatch.setattr(run, "read_queue", lambda: queue)
    monkeypatch.setattr(run, "host_name", lambda: "vm (SomeCPU-AVX2)")
    ran: list[str] = []
    monkeypatch.setattr(run, "run_cell", lambda cell: ran.append(cell.label()) or 0)
    lock = RunDirLock(queue[4].run_dir).acquire()
    try:
        assert RunDirLock.held(queue[4].run_dir) and not RunDirLock.held(queue[0].run_dir)
        slots = run.plan(queue, 100, 2, {})
        assert [[c.label() for c in slot] for slot in slots] == [
            ["td3 Ant-v5 seed 0", "td3 Ant-v5 seed 2 (to step 200000)"], ["td3 Ant-v5 seed 1"]]
        plan_file = bench / "plan.json"
        run.write_plan(plan_file, slots, deadline=run.time.time() + 100 * 60)
        run.drive(plan_file)
    finally:
        lock.release()
    assert sorted(ran) == ["sac Ant-v5 seed 0 (to step 100000)", "td3 Ant-v5 seed 0", "td3 Ant-v5 seed 1",
                           "td3 Ant-v5 seed 2 (to step 200000)"]
    assert not RunDirLock.held(queue[4].run_dir)  # the probe took no lock of its own


def test_a_queue_row_that_does_not_read_is_named_with_its_line(tmp_path):
    """An override list with an unquoted comma splits the row into more fields: one line names the file, the row
    and the fix, where a bare float() error named neither."""
    good = tmp_path / "queue.csv"
    good.write_text('name,algo,env,seed,overrides,minutes\n'
                    'td3-paper,td3,walker2d,0,"network.hidden_sizes=[400,300] algo.batch_size=100",45\n')
    assert run.read_queue(good)[0].overrides == ("network.hidden_sizes=[400,300]", "algo.batch_size=100")
    bad = tmp_path / "bad.csv"
    bad.write_text('name,algo,env,seed,overrides,minutes\ntd3,td3,hopper,0,,40\n'
                   'td3-paper,td3,walker2d,0,network.hidden_sizes=[400,300],45\n')
    with pytest.raises(run.QueueError, match=r"bad\.csv:3: a row is name,algo,env,seed,overrides,minutes \(quote"):
        run.read_queue(bad)
    short = tmp_path / "short.csv"
    short.write_text("name,algo,env,seed,overrides,minutes\ntd3,td3,hopper\n")
    with pytest.raises(run.QueueError, match=r"short\.csv:2: "):
        run.read_queue(short)


def test_each_driver_log_line_is_one_write(monkeypatch):
    """The driver's jobs are threads sharing its log: a line written in two pieces (print's text, then its
    newline) let two jobs' lines run together, so each line must reach the file in one write."""
    writes: list[str] = []
    monkeypatch.setattr(run.sys, "stdout", SimpleNamespace(write=writes.append, flush=lambda: None))
    run.log_line("start td3 Ant-v5 seed 2: ...")
    run.log_line("driver done")
    assert writes == ["start td3 Ant-v5 seed 2: ...\n", "driver done\n"]


def test_a_sigterm_lets_the_running_run_note_its_end_and_starts_no_other_cell(bench, monkeypatch):
    """`kill -- -<driver's group>` reaches the driver as well as its runs: the driver waits for the running run
    (here one that ends as a stopped rl-train does, exit 143), so run_cell can note its end, starts none of the
    planned cells after it, and gives SIGTERM its handler back."""
    queue = cells(("td3", "ant", 0, 10), ("td3", "ant", 1, 10), ("td3", "ant", 2, 10))
    monkeypatch.setattr(run, "read_queue", lambda: queue)
    monkeypatch.setattr(run, "host_name", lambda: "vm (SomeCPU-AVX2)")
    lines: list[str] = []
    monkeypatch.setattr(run, "log_line", lines.append)
    ran: list[str] = []

    def stopped_run(cell) -> int:
        ran.append(cell.label())
        os.kill(os.getpid(), signal.SIGTERM)  # the group's kill; the run then checkpoints and exits
        deadline = time.monotonic() + 10
        while not any(line.startswith("SIGTERM") for line in lines) and time.monotonic() < deadline:
            time.sleep(0.01)
        return 143

    monkeypatch.setattr(run, "run_cell", stopped_run)
    before = signal.getsignal(signal.SIGTERM)
    slots = run.plan(queue, 100, 1, {})
    assert [c.label() for c in slots[0]] == ["td3 Ant-v5 seed 0", "td3 Ant-v5 seed 1", "td3 Ant-v5 seed 2"]
    plan_file = bench / "plan.json"
    run.write_plan(plan_file, slots, deadline=time.time() + 100 * 60)
    run.drive(plan_file)
    assert ran == ["td3 Ant-v5 seed 0"]
    assert lines[-2:] == ["SIGTERM: no other run starts; the driver waits for the running ones", "driver done"]
    assert signal.getsignal(signal.SIGTERM) is before


DRIVER_WITH_A_RUN = """
import signal, subprocess, sys
signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(7))  # before the pid file says it is ready
run = subprocess.Popen(["sleep", "60"])  # a run in the driver's process group
with open(sys.argv[3], "w") as out:
    out.write(str(run.pid))
run.wait()
"""


def test_drain_signals_the_driver_alone_so_its_running_run_goes_on(bench, capsys):
    """--drain is for a plan that would run past the end of a stretch of work: the driver gets SIGTERM (it then
    starts no other run), the runs in its group do not, unlike --pause's group signals."""
    (bench / "sweep").mkdir()
    run_pid_file = bench / "run.pid"
    driver = subprocess.Popen([sys.executable, "-c", DRIVER_WITH_A_RUN, "run.py", "--drive", str(run_pid_file)],
                              start_new_session=True)
    try:
        deadline = time.monotonic() + 20
        while not (run_pid_file.is_file() and run_pid_file.read_text()) and time.monotonic() < deadline:
            time.sleep(0.01)
        running = int(run_pid_file.read_text())
        (bench / "sweep" / "driver.pid").write_text(f"{driver.pid}\n")
        run.run_action(SimpleNamespace(next=False, collect=False, status=False, pause=False, unpause=False,
                                       drain=True))
        assert driver.wait(timeout=20) == 7  # its SIGTERM handler ran
        assert os.getpgid(running) == driver.pid  # the run is alive, still in the driver's group
        assert "the running runs go on to their end" in capsys.readouterr().out
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(driver.pid, signal.SIGKILL)
        driver.wait()


def test_a_run_recorded_only_on_another_cpu_kind_is_scaled_to_this_one(bench, monkeypatch):
    """SAC Hopper ran only on a CPU that took 2x the queue's guesses; this one takes 0.5x: its 120 recorded
    minutes become 30 here. Once this CPU kind has recorded the task, its own running time is used."""
    queue = cells(("sac", "hopper", 0, 60), ("sac", "hopper", 1, 60), ("td3", "ant", 0, 60))
    monkeypatch.setattr(run, "read_queue", lambda: queue)
    monkeypatch.setattr(run, "host_name", lambda: "vm (Fast-AVX2)")

    def row(cell, host: str, minutes: float) -> dict[str, str]:
        return {"record": cell.record.name, "name": cell.name, "env_id": cell.env_id, "seed": str(cell.seed),
                "steps": str(run.STEPS), "host": host, "running_s": str(minutes * 60)}

    ledger = {"a": row(queue[0], "vm (Slow-AVX512)", 120), "b": row(queue[2], "vm (Fast-AVX2)", 30)}
    minutes, source = run.estimated_minutes(queue[1], ledger)
    assert minutes == pytest.approx(30.0) and "another CPU kind" in source
    ledger["c"] = row(queue[0], "vm (Fast-AVX2)", 50)
    assert run.estimated_minutes(queue[1], ledger) == (pytest.approx(50.0), "recorded running time of 1 run(s)")


def test_a_machine_that_runs_its_cells_faster_than_recorded_scales_the_others_estimates(bench, monkeypatch):
    """SAC Hopper seed 0 runs here at 15 min per 300k where the records made before this machine started say 60
    (the queue's guess, at this CPU kind's 1.0x): TD3 Ant seed 0, recorded at 60 min before, is estimated at 15.
    The local run's own record, made since this machine started, is neither its base nor a record of this speed
    counted twice; with no local run the estimate is the record's."""
    queue = cells(("sac", "hopper", 0, 60), ("td3", "ant", 0, 60), ("td3", "ant", 1, 60))
    monkeypatch.setattr(run, "read_queue", lambda: queue)
    monkeypatch.setattr(run, "host_name", lambda: "vm (Fast-AVX2)")
    monkeypatch.setattr(run, "booted_at", lambda: run.epoch("2026-12-24 03:00:00 UTC"))

    def row(cell, minutes: float, started: str) -> dict[str, str]:
        return {"record": cell.record.name, "name": cell.name, "env_id": cell.env_id, "seed": str(cell.seed),
                "steps": str(run.STEPS), "host": "vm (Fast-AVX2)", "running_s": str(minutes * 60),
                "started": started}

    ledger = {"own": row(queue[0], 15, "2026-12-24 04:00:00 UTC"),
              "before": row(queue[2], 60, "2026-12-20 10:00:00 UTC")}
    assert run.estimated_minutes(queue[1], ledger) == (pytest.approx(60.0), "recorded running time of 1 run(s)")
    local = queue[0].run_dir
    local.mkdir(parents=True)
    rows = ["step,sps,time_s", *(f"{step},333,{(step - 31_000) * 0.003:.1f}" for step in range(31_000, 91_000, 1000))]
    (local / "train.csv").write_text("\n".join(rows) + "\n")
    assert run.speed_here(ledger) == (pytest.approx(0.25), 1)
    minutes, source = run.estimated_minutes(queue[1], ledger)
    assert minutes == pytest.approx(15.0)
    assert source == "recorded running time of 1 run(s), x0.25 for this machine now (1 local run(s))"


def test_a_new_preset_is_estimated_from_a_local_run_of_its_algorithm_on_that_task(bench, monkeypatch):
    """sac-bhatt Humanoid has never run; sac-paper Humanoid ran here at 0.02 s per step (100 min per 300k): that
    is its estimate, named as such, rather than the queue's first guess or a TD3 run's rate (and with no local run,
    sac-paper's record's). A run or record of its own queue name, once there, is preferred."""
    queue = [run.Cell("sac-bhatt", "sac", "humanoid", 0, ("experiment=sac_bhatt",), 30),
             run.Cell("sac-paper", "sac", "humanoid", 0, ("experiment=sac_haarnoja",), 30),
             run.Cell("td3", "td3", "humanoid", 0, (), 30)]
    monkeypatch.setattr(run, "read_queue", lambda path=run.QUEUE: queue)

    def local_run(cell, seconds_per_step: float) -> None:
        cell.run_dir.mkdir(parents=True)
        rows = ["step,sps,time_s", *(f"{step},50,{(step - 31_000) * seconds_per_step:.1f}"
                                     for step in range(31_000, 91_000, 1000))]
        (cell.run_dir / "train.csv").write_text("\n".join(rows) + "\n")

    monkeypatch.setattr(run, "host_name", lambda: "vm (Fast-AVX2)")
    ledger = {name: {"record": f"{name}.csv", "name": name, "algo": algo, "env_id": "Humanoid-v5", "seed": "0",
                     "steps": str(run.STEPS), "host": "vm (Fast-AVX2)", "running_s": str(minutes * 60)}
              for name, algo, minutes in (("sac-paper", "sac", 90), ("td3", "td3", 20))}
    assert run.recorded_rate(queue[0], ledger) == (pytest.approx(90 * 60 / run.STEPS),
                                                   "recorded running time of 1 run(s) of sac under other queue names")
    local_run(queue[2], 0.005)
    local_run(queue[1], 0.02)
    minutes, source = run.estimated_minutes(queue[0], {})
    assert minutes == pytest.approx(100.0) and source == "measured here (sac-paper/humanoid_seed0)"
    own = {**ledger["sac-paper"], "record": "own.csv", "name": "sac-bhatt", "running_s": str(60 * 60)}
    source = run.estimated_minutes(queue[0], {"own": own})[1]  # its own record first, scaled to this machine
    assert source.startswith("recorded running time of 1 run(s), x") and "other queue names" not in source
    local_run(queue[0], 0.01)
    assert run.estimated_minutes(queue[0], {})[1] == "measured here (humanoid_seed0)"


def test_a_cell_not_started_is_estimated_from_the_median_of_its_names_local_runs(bench, monkeypatch):
    """Three seeds of SAC Hopper ran here at 0.01, 0.03 and 0.012 s per step (one in a slow stretch of the host):
    seed 3 is estimated at their median, 0.012 s (60 min per 300k), not at whichever run is listed first; once it
    has started, its own rate is used."""
    queue = cells(*(("sac", "hopper", seed, 60) for seed in range(4)))
    monkeypatch.setattr(run, "read_queue", lambda path=run.QUEUE: queue)
    monkeypatch.setattr(run, "host_name", lambda: "vm (Fast-AVX2)")

    def local_run(cell, seconds_per_step: float) -> None:
        cell.run_dir.mkdir(parents=True)
        rows = ["step,sps,time_s", *(f"{step},50,{(step - 31_000) * seconds_per_step:.1f}"
                                     for step in range(31_000, 91_000, 1000))]
        (cell.run_dir / "train.csv").write_text("\n".join(rows) + "\n")

    for cell, rate in zip(queue[:3], (0.01, 0.03, 0.012), strict=True):
        local_run(cell, rate)
    minutes, source = run.estimated_minutes(queue[3], {})
    assert minutes == pytest.approx(0.012 * run.STEPS / 60)
    assert source == "measured here (hopper_seed0, hopper_seed1, hopper_seed2)"
    local_run(queue[3], 0.02)
    minutes, source = run.estimated_minutes(queue[3], {})
    assert minutes == pytest.approx(0.02 * run.STEPS / 60) and source == "measured here (hopper_seed3)"


def test_a_pid_file_whose_pid_is_now_another_process_names_no_driver(bench):
    """driver.pid outlives its driver; if its pid now belongs to an unrelated process (here: a sleep), --pause
    must not stop that process's group."""
    (bench / "sweep").mkdir()
    other = subprocess.Popen(["sleep", "30"])
    try:
        (bench / "sweep" / "driver.pid").write_text(f"{other.pid}\n")
        assert run.driver_pid() is None
        driver = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)", "run.py", "--drive"])
        try:
            cmdline = Path(f"/proc/{driver.pid}/cmdline")
            deadline = time.monotonic() + 10
            while b"--drive" not in cmdline.read_bytes() and time.monotonic() < deadline:
                time.sleep(0.01)  # until the child has exec'd: before that its cmdline is pytest's
            (bench / "sweep" / "driver.pid").write_text(f"{driver.pid}\n")
            assert run.driver_pid() == driver.pid
        finally:
            driver.kill()
            driver.wait()
    finally:
        other.kill()
        other.wait()


def test_a_local_run_that_differs_from_its_record_never_replaces_it(bench, capsys):
    """The cell run again here (another CPU or commit gives other last bits): the committed record stays."""
    cell = cells(("td3", "hopper", 0, 40))[0]
    recorded = cell.record.read_text()
    header, *rows = recorded.splitlines(keepends=True)
    (cell.run_dir / ".hydra").mkdir(parents=True)
    (cell.run_dir / ".hydra" / "config.yaml").write_text(
        "algo: {name: td3}\nenv: {id: Hopper-v5}\nseed: 0\ntotal_steps: 300000\n")
    step, episodes, _, *rest = rows[-1].rstrip("\n").split(",")
    changed = ",".join([step, episodes, "1.5", *rest]) + "\n"
    (cell.run_dir / "eval.csv").write_text(header + "".join(rows[:-1]) + changed)
    assert run.read_ledger().get(cell.record.name) is None
    assert run.collect_local([cell]) == []
    assert cell.record.read_text() == recorded
    assert "differs from its record" in capsys.readouterr().err


def test_like_for_like_puts_paper_preset_and_defaults_in_one_row_and_aggregates_only_complete_tasks(bench):
    envs = {"HalfCheetah-v5": "halfcheetah", "Hopper-v5": "hopper", "Walker2d-v5": "walker2d", "Ant-v5": "ant"}
    for env_id in envs:
        for seed in (0, 1, 2):
            name = f"td3_{env_id}_seed{seed}.csv"
            shutil.copyfile(REPO / "benchmarks" / "mujoco" / "results" / "runs" / name, run.RECORDS / name)
    queue = [run.Cell("td3", "td3", env, seed, (), 40) for env in envs.values() for seed in (0, 1, 2)]
    queue.append(run.Cell("td3-fujimoto", "td3", "hopper", 0, ("experiment=td3_fujimoto",), 40))
    runs = run.recorded_runs(queue)
    text = run.like_for_like(runs, queue)
    hopper = next(line for line in text.splitlines() if line.startswith("| Hopper-v5"))
    cells_of_row = [c.strip() for c in hopper.strip("|").split("|")]
    assert cells_of_row[1:5] == ["659 ± 793", "2410 ± 949", "-", "-"]  # the paper's mean ± sd; no preset run yet
    finals = sorted(r.final_return for r in runs if r.env_id == "Hopper-v5")
    assert cells_of_row[6].startswith(f"{sum(finals) / 3:.0f} [") and cells_of_row[6].endswith("(n=3)")
    # IQM over the 12 default runs of return / paper's 300k: the mean of the middle six, computed here by hand
    scores = sorted(r.final_return / run.PAPER_TD3_300K[r.env_id] for r in runs)
    iqm_line = next(line for line in text.splitlines() if line.startswith("| IQM"))
    assert f"| {sum(scores[3:9]) / 6:.2f} [" in iqm_line and "- (0 of 4 tasks at 3 seeds)" in iqm_line
    assert 'typical" TD3 figures, with no step budget: HalfCheetah ~10,000' in text


def test_an_algorithm_with_two_presets_gets_a_column_pair_for_each_and_an_iqm_for_each(bench):
    """SAC's figures come from runs with other settings than softlearning's: the preset with those settings
    (sac_bhatt, no records here yet) comes first, softlearning's (sac_haarnoja) after it, each with its own IQM."""
    envs = {"HalfCheetah-v5": "halfcheetah", "Hopper-v5": "hopper", "Walker2d-v5": "walker2d", "Ant-v5": "ant",
            "Humanoid-v5": "humanoid"}
    for env_id in envs:
        for seed in (0, 1, 2):
            name = f"sac-paper_{env_id}_seed{seed}.csv"
            shutil.copyfile(REPO / "benchmarks" / "mujoco" / "results" / "runs" / name, run.RECORDS / name)
    queue = [run.Cell(name, "sac", env, seed, (f"experiment={option}",), 80)
             for name, option in (("sac-bhatt", "sac_bhatt"), ("sac-paper", "sac_haarnoja"))
             for env in envs.values() for seed in (0, 1, 2)]
    runs = run.recorded_runs(queue)
    lines = run.like_for_like(runs, queue).splitlines()
    lines = lines[next(i for i, line in enumerate(lines) if line.startswith("**SAC**")):]
    header = next(line for line in lines if line.startswith("| task"))
    assert header == ("| task | paper 100k | paper 300k | sac_bhatt 100k | sac_bhatt 300k | sac_haarnoja 100k | "
                      "sac_haarnoja 300k | defaults 100k | defaults 300k |")
    cheetah = [c.strip() for c in next(line for line in lines if line.startswith("| HalfCheetah-v5")).split("|")]
    assert cheetah[2:6] == ["6156 ± 738", "8593 ± 1016", "-", "-"]
    finals = [r.final_return for r in runs if r.env_id == "HalfCheetah-v5"]
    assert cheetah[7].startswith(f"{sum(finals) / 3:.0f} [") and cheetah[9] == "-"
    iqm = [c.strip() for c in next(line for line in lines if line.startswith("| IQM")).split("|")]
    assert len(iqm) == len(header.split("|"))
    assert iqm[5] == "- (0 of 5 tasks at 3 seeds)" and iqm[7][0].isdigit() and iqm[9] == "- (0 of 5 tasks at 3 seeds)"


@pytest.mark.parametrize("damage", ["torn", "empty", "short"])
def test_a_damaged_record_stops_collect_with_its_name_and_status_says_so(damage, bench, capsys, monkeypatch):
    """A torn, empty or short record once left a seed out of a mean, or put a 295k value under "at 300k", or gave
    a traceback: every table is built from whole runs or not at all."""
    queue = cells(("td3", "hopper", 0, 40), ("td3", "hopper", 1, 40))
    record = queue[1].record
    text = record.read_text()
    lines = text.splitlines(keepends=True)
    record.write_text({"torn": text[: len(text) - 7], "empty": "", "short": "".join(lines[:-1])}[damage])
    with pytest.raises(run.RecordError, match=rf"^1 record\(s\) not a whole run, nothing rebuilt: .*{record.name}"):
        run.recorded_runs(queue)
    assert run.record_problem(queue[0]) is None and run.record_problem(queue[1]) is not None
    monkeypatch.setattr(run, "read_queue", lambda path=run.QUEUE: queue)  # --status reads queue.csv otherwise
    run.status()
    status = capsys.readouterr().out
    assert "td3 Hopper-v5 seed 1" in status and "damaged record" in status


def test_the_committed_tables_are_what_collect_makes_and_the_docs_include_them():
    """results/provenance.md is runs.csv as a table (nobody writes it by hand); the benchmark page includes it and
    table.md (pymdownx.snippets, a missing file fails make docs) instead of carrying copies; the README's copy
    (GitHub cannot include) is table.md's like-for-like part."""
    assert (run.RESULTS / "provenance.md").read_text() == run.provenance(run.read_ledger())
    rows = run.read_ledger().values()
    assert sum(line.count(" seed ") for line in (run.RESULTS / "provenance.md").read_text().splitlines()) == len(rows)
    page = (REPO / "docs" / "benchmark.md").read_text()
    assert '--8<-- "table.md"' in page and '--8<-- "provenance.md"' in page and run.TABLE_START not in page
    readme = (REPO / "README.md").read_text()
    copy = readme.split(run.TABLE_START, 1)[1].split(run.TABLE_END, 1)[0].strip()
    assert copy and copy in (run.RESULTS / "table.md").read_text()


def test_a_long_cell_runs_in_segments_that_continue_from_its_checkpoint(bench):
    """A 300-minute cell in a 150-minute window runs to 100k (the furthest segment end that fits: 200k would need
    200), with total_steps of that segment; from a checkpoint at 100k the next window's segment ends at 200k, from
    250k the rest fits whole; the segment's end is never the cell's record (collect waits for 300k)."""
    (cell,) = cells(("td7", "ant", 0, 300))
    part = run.fitting(cell, 150, {})
    assert part.until == 100_000 and part == cell and part.label() == "td7 Ant-v5 seed 0 (to step 100000)"
    assert "total_steps=100000" in part.command() and "resume=auto" in part.command()
    checkpoints = cell.run_dir / "checkpoints"
    checkpoints.mkdir(parents=True)
    (checkpoints / "step_0000100000.pt").write_bytes(b"")
    assert run.fitting(cell, 150, {}).until == 200_000
    (checkpoints / "step_0000250000.pt").write_bytes(b"")
    rest = run.fitting(cell, 150, {})
    assert rest.until == run.STEPS and "total_steps=300000" in rest.command()
    assert run.fitting(cells(("td7", "ant", 1, 300))[0], 90, {}) is None  # 100k needs 100 min

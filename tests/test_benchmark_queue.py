"""The MuJoCo benchmark queue (benchmarks/mujoco/run.py): planning by minutes in queue order, and collecting that
adds records without ever dropping one, with tables built from the records alone."""

from __future__ import annotations

import importlib.util
import shutil
import sys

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
    assert [[c.label() for c in slot] for slot in run.plan(queue, 100, 2, {})] == [
        ["sac Hopper-v5 seed 0", "td3 Ant-v5 seed 1"], ["sac Hopper-v5 seed 1"]]
    assert run.plan(queue, 20, 2, {}) == []
    # a continued run needs only what is left after its checkpoint
    checkpoints = bench / "sweep" / "sac" / "hopper_seed0" / "checkpoints"
    checkpoints.mkdir(parents=True)
    (checkpoints / "step_0000270000.pt").write_bytes(b"")
    assert [c.label() for c in run.plan(queue[:1], 10, 1, {})[0]] == ["sac Hopper-v5 seed 0"]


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

"""Exact resume after SIGKILL, graceful stop on signals, checkpoint safety, divergence guard."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import time
from pathlib import Path

import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from rl_cli.commands.train import train
from rl_cli.rundir.checkpoint import FORMAT, Checkpointer, CheckpointError, load

from .conftest import RL_TRAIN, TINY, algo_options, compose_cfg, narrow, train_cli

BASE = ["total_steps=900", "learning_starts=200", "algo.batch_size=64", "eval.every=300", "eval.episodes=2",
        "log.every=100", "checkpoint.every=300", "log.progress=false", "threads=1"]
CASES = {
    "td3-gaussian": ["env=pendulum", "algo=td3", "noise=gaussian"],
    # switches that bring their own state share a case (each case runs three processes): OU's noise state with
    # several envs and n-step windows; with DDPG, updates owed to an episode's end when the kill lands mid-episode
    # (checkpoints at 300 and 600 of 200-step episodes)
    "ddpg-ou-episode-updates": ["env=pendulum", "algo=ddpg", "noise=ou", "update_schedule=episode"],
    "td3-ou-3envs-nstep3": ["env=pendulum", "algo=td3", "noise=ou", "env.num_envs=3", "algo.n_step=3"],
    "td3-hopper-mujoco": ["env=hopper", "algo=td3", "noise=gaussian"],
    "sac-pendulum": ["env=pendulum", "algo=sac"],
    # 64-64: bf16 is emulated on CPUs without bf16 units (AVX2), where a 256-256 run took 32 CPU-s alone here and this 6
    "td3-bf16": ["env=pendulum", "algo=td3", "precision=bf16", "network.hidden_sizes=[64,64]"],
}
# every other registered algorithm on Pendulum with its defaults, its networks 64 wide (the width changes nothing
# that is saved or restored; TD7's 256-wide case cost 39 CPU s beside a benchmark job, most of it in updates)
CASES.update({f"{a}-pendulum": ["env=pendulum", f"algo={a}", *narrow(a, 64)] for a in algo_options()
              if not any(f"algo={a}" in args for args in CASES.values())})


def start(args: list[str]) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    return subprocess.Popen([str(RL_TRAIN), *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env)


def wait_for_checkpoint(run_dir: Path, proc: subprocess.Popen, timeout: float = 120) -> None:
    deadline = time.monotonic() + timeout
    while not list((run_dir / "checkpoints").glob("step_*.pt")):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "no checkpoint appeared"
        time.sleep(0.05)


def params(run_dir: Path) -> dict[str, torch.Tensor]:
    agent = load(run_dir / "checkpoints" / "last.pt")["agent"]
    return {f"{net}.{k}": v for net in ("actor", "critic", "actor_target", "critic_target", "temperature")
            if net in agent for k, v in agent[net].items()}


def column(path: Path, index: int = 0) -> list[str]:
    return [line.split(",")[index] for line in path.read_text().splitlines()[1:]]


# one case in make test-fast, every case in make test (each one runs two real processes: 80-90 s beside a benchmark job)
FAST_CASES = {"td3-gaussian"}


@pytest.mark.parametrize("case", [c if c in FAST_CASES else pytest.param(c, marks=pytest.mark.slow)
                                  for c in sorted(CASES)])
def test_sigkill_then_resume_auto_is_the_uninterrupted_run(case, tmp_path):
    """The killed run is a real process; the resume and the uninterrupted reference run through rl-train's entry
    in this process (each new process would cost a torch import: most of a case's CPU time)."""
    args = [*BASE, *CASES[case]]
    ref, cut = tmp_path / "ref", tmp_path / "cut"
    proc = start([*args, f"hydra.run.dir={cut}"])
    wait_for_checkpoint(cut, proc)
    time.sleep(0.3)  # somewhere after the checkpoint, mid-step
    proc.send_signal(signal.SIGKILL)
    proc.communicate()
    assert proc.returncode == -signal.SIGKILL
    total = int([a for a in args if a.startswith("total_steps=")][-1].split("=")[1])
    assert int(column(cut / "eval.csv")[-1]) < total  # really cut short before the end

    resumed = train_cli(*args, f"hydra.run.dir={cut}", "resume=auto")
    assert resumed.returncode == 0, resumed.stderr
    assert "resuming from" in resumed.stdout
    reference = train_cli(*args, f"hydra.run.dir={ref}")
    assert reference.returncode == 0, reference.stderr
    assert (cut / "eval.csv").read_bytes() == (ref / "eval.csv").read_bytes()
    assert column(cut / "train.csv") == column(ref / "train.csv")  # no duplicate or missing rows
    assert column(cut / "train.csv", 5) == column(ref / "train.csv", 5)  # same critic losses
    ref_params, cut_params = params(ref), params(cut)
    assert ref_params.keys() == cut_params.keys()
    assert all(torch.equal(ref_params[k], cut_params[k]) for k in ref_params)
    events = EventAccumulator(str(cut / "tb"))
    events.Reload()
    assert [e.step for e in events.Scalars("eval/return_mean")] == [int(s) for s in column(ref / "eval.csv")]


def eval_row(step: int, value: float) -> dict[str, float]:
    return {"step": step, "episodes": 1, "return_mean": value, "return_std": 0.0, "return_min": value,
            "return_max": value, "length_mean": 200.0}


def test_a_resume_opened_in_the_cut_runs_second_is_read_after_it(tmp_path):
    """TensorBoard reads a run's event files in name order: the second the writer opened, the host, then the pid. A
    resume in the same second as the run it continues (killed within a second of its start) and from a lower pid was
    read first, so its purge of the steps past the checkpoint came before them: on the AVX-512 EPYC two SIGKILL cases
    above read eval steps 600, 900, 300. The killed run's file is named here as such a run's would be."""
    from rl_cli.rundir.logs import RunLogger

    first = RunLogger(tmp_path, total_steps=300, progress=False).open()
    for step in (100, 200, 300):
        first.log_eval(eval_row(step, float(step)))
    first.close()
    (cut,) = (tmp_path / "tb").glob("events.out.tfevents.*")
    # this second, and a pid that sorts after every real one ("99999999" follows any pid of up to 7 digits)
    cut.rename(cut.with_name(f"events.out.tfevents.{int(time.time()):010d}.{socket.gethostname()}.99999999.0"))
    resumed = RunLogger(tmp_path, total_steps=300, progress=False, resume_step=200).open()
    resumed.log_eval(eval_row(300, -1.0))
    resumed.close()
    events = EventAccumulator(str(tmp_path / "tb"))
    events.Reload()
    assert [(e.step, e.value) for e in events.Scalars("eval/return_mean")] == [(100, 100.0), (200, 200.0),
                                                                               (300, -1.0)]


def test_a_clock_behind_the_event_files_is_waited_for_two_seconds_at_most(tmp_path):
    """A run continued on a machine whose clock is behind the file's second is not held up for long."""
    from rl_cli.rundir.logs import EVENT_FILE_WAIT_S, wait_past_event_files

    (tmp_path / f"events.out.tfevents.{2_000_000_000:010d}.host.1.0").touch()
    slept: list[float] = []
    wait_past_event_files(tmp_path, clock=lambda: 1_800_000_000.0, sleep=slept.append)
    assert 0 < sum(slept) <= EVENT_FILE_WAIT_S + 1e-9
    ticks = iter([1_999_999_999.5, 1_999_999_999.9, 2_000_000_000.0, 2_000_000_001.0])
    slept.clear()
    wait_past_event_files(tmp_path, clock=lambda: next(ticks), sleep=slept.append)
    assert len(slept) == 3  # until the clock is past the file's second, no longer


# make test only (16 s of make test-fast on the AVX-512 EPYC): test-fast still resumes a killed run exactly (the
# SIGKILL case above) and stops on Ctrl-C in real processes (test_trust.py and test_trust2.py)
@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_signal_writes_checkpoint_and_exits_cleanly_then_resumes_exactly(signum, tmp_path):
    args = [*BASE, "env=pendulum"]
    ref, cut = tmp_path / "ref", tmp_path / "cut"
    proc = start([*args, f"hydra.run.dir={cut}"])
    wait_for_checkpoint(cut, proc)
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signum, err
    assert f"stopped by {signal.Signals(signum).name} at step" in err and "Traceback" not in err
    step = int(err.split(" at step ")[1].split(";")[0])
    assert load(cut / "checkpoints" / "last.pt")["counters"]["step"] == step
    assert column(cut / "eval.csv")[-1] == str(step // 300 * 300)
    resumed = train_cli(*args, f"hydra.run.dir={cut}", "resume=auto")  # as in the SIGKILL case: in this process
    assert resumed.returncode == 0, resumed.stderr
    assert train_cli(*args, f"hydra.run.dir={ref}").returncode == 0
    assert (cut / "eval.csv").read_bytes() == (ref / "eval.csv").read_bytes()


def test_resume_auto_without_checkpoints_starts_fresh(tmp_path):
    result = train(compose_cfg([*TINY, "resume=auto"]), run_dir=tmp_path)
    assert load(tmp_path / "checkpoints" / "last.pt")["counters"]["step"] == 400
    assert result == float(column(tmp_path / "eval.csv", 2)[-1])


def test_keeps_last_k_and_falls_back_past_a_corrupted_newest(tmp_path, capsys):
    cfg = compose_cfg([*TINY, "checkpoint.every=100", "checkpoint.keep=3"])
    train(cfg, run_dir=tmp_path)
    ckpt = Checkpointer(tmp_path, keep=3)
    history = ckpt.history()
    assert [p.name for p in history] == [f"step_{s:010d}.pt" for s in (400, 300, 200)]
    assert os.path.samefile(ckpt.last_path, history[0])
    assert all(Checkpointer.buffer_path(p).exists() for p in history)
    data = history[0].read_bytes()
    history[0].write_bytes(data[: len(data) // 2])  # a torn write of the newest
    capsys.readouterr()
    train(compose_cfg([*TINY, "checkpoint.every=100", "checkpoint.keep=3", "total_steps=500", "resume=auto"]),
          run_dir=tmp_path)
    captured = capsys.readouterr()
    assert f"warning: checkpoint {history[0]} is unreadable" in captured.err
    assert f"resuming from {history[1]} at step 300" in captured.out
    assert column(tmp_path / "eval.csv") == ["200", "400", "500"]  # the 400 row was re-made after the resume


def test_no_valid_checkpoint_stops_with_one_line(tmp_path):
    train(compose_cfg(TINY), run_dir=tmp_path)
    for path in Checkpointer(tmp_path).history():
        path.write_bytes(b"not a checkpoint")
    result = train_cli(*TINY, f"hydra.run.dir={tmp_path}", "resume=auto")
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert lines[-1].startswith("error: no valid checkpoint in ")


class RunsCode:
    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_checkpoint_with_a_pickled_object_is_refused_and_never_run(tmp_path):
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.pt"
    torch.save({"format": FORMAT, "payload": RunsCode(str(marker))}, evil)
    with pytest.raises(CheckpointError, match="refused"):
        Checkpointer(tmp_path).open(evil)
    result = train_cli(*TINY, f"hydra.run.dir={tmp_path / 'run'}", f"resume={evil}")
    assert result.returncode == 2
    assert "refused" in result.stderr.strip().splitlines()[-1]
    assert not marker.exists()


def test_tampered_saved_config_cannot_name_code(tmp_path):
    run = tmp_path / "run"
    assert train_cli(*TINY, f"hydra.run.dir={run}").returncode == 0
    saved = run / ".hydra" / "config.yaml"
    marker = tmp_path / "pwned"
    text = saved.read_text().replace("kind: gaussian", "_target_: os.system")
    saved.write_text(text + "\n# tampered\n")
    assert "os.system" in saved.read_text()
    again = train_cli("--config-path", str(run / ".hydra"), "--config-name", "config",
                      f"hydra.run.dir={tmp_path / 'again'}", f"+noise.command=touch {marker}")
    assert again.returncode == 2
    assert "noise.kind='os.system' is not allowed" in again.stderr.strip().splitlines()[-1]
    assert not marker.exists()


def test_an_older_runs_saved_config_runs_again_as_it_did(tmp_path):
    """A saved config from before the registry named the agent and the noise by class path: rerun through
    --config-path it gives the same run (the names map through the alias tables)."""
    run = tmp_path / "run"
    assert train_cli(*TINY, f"hydra.run.dir={run}").returncode == 0
    saved = run / ".hydra" / "config.yaml"
    old = (saved.read_text().replace("agent: td3", "_target_: rl_cli.agents.td3.TD3Agent")
           .replace("kind: gaussian", "_target_: rl_cli.noise.GaussianNoise").replace("update_schedule: step\n", "")
           .replace("replay:\n  kind: uniform\n", ""))
    assert "rl_cli.agents.td3.TD3Agent" in old and "update_schedule" not in old and "\nreplay:" not in old
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "config.yaml").write_text(old)
    again = train_cli("--config-path", str(tmp_path / "old"), "--config-name", "config",
                      f"hydra.run.dir={tmp_path / 'again'}")
    assert again.returncode == 0, again.stderr
    assert (tmp_path / "again" / "eval.csv").read_text() == (run / "eval.csv").read_text()


def test_incompatible_resume_is_refused(tmp_path):
    train(compose_cfg(TINY), run_dir=tmp_path / "a")
    result = train_cli(*TINY, "algo=ddpg", f"hydra.run.dir={tmp_path / 'b'}", f"resume={tmp_path / 'a'}")
    assert result.returncode == 2
    line = result.stderr.strip().splitlines()[-1]
    assert "resume:" in line and "algo." in line
    other_env = train_cli(*TINY, "env.id=MountainCarContinuous-v0", f"hydra.run.dir={tmp_path / 'c'}",
                          f"resume={tmp_path / 'a' / 'checkpoints' / 'last.pt'}")
    assert other_env.returncode == 2 and "env.id" in other_env.stderr.strip().splitlines()[-1]


def test_divergence_stops_with_message_and_diverged_checkpoint(tmp_path):
    result = train_cli(*TINY, "algo.reward_scale=1e38", f"hydra.run.dir={tmp_path}")
    assert result.returncode == 3, result.stderr
    line = result.stderr.strip().splitlines()[-1]
    assert line.startswith("error: training diverged at step ") and "critic_loss" in line
    assert (tmp_path / "checkpoints" / "diverged.pt").exists()
    assert load(tmp_path / "checkpoints" / "last.pt")["counters"]["step"] == 200  # the last good one


def test_without_buffer_checkpoints_resume_warns(tmp_path, capsys):
    train(compose_cfg([*TINY, "checkpoint.replay_buffer=false"]), run_dir=tmp_path)
    assert not list((tmp_path / "checkpoints").glob("*.buffer.pt"))
    assert "inexact" in capsys.readouterr().err
    train(compose_cfg([*TINY, "checkpoint.replay_buffer=false", "total_steps=500", "resume=auto"]),
          run_dir=tmp_path)
    assert "holds no replay buffer" in capsys.readouterr().err


def test_graceful_stop_flags_first_signal_and_second_ctrl_c_interrupts():
    from rl_cli.training.graceful_stop import GracefulStop

    before = signal.getsignal(signal.SIGINT)  # default_int_handler, or SIG_IGN in a background job
    stop = GracefulStop().install()
    try:
        os.kill(os.getpid(), signal.SIGINT)
        assert stop.requested and stop.signum == signal.SIGINT
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
    finally:
        stop.uninstall()
    assert signal.getsignal(signal.SIGINT) is before


def test_preemption_signal_chains_to_the_handler_installed_before():
    from rl_cli.training.graceful_stop import GracefulStop

    calls = []

    def submitit_like(signum, frame):
        calls.append(signum)

    previous = signal.signal(signal.SIGUSR2, submitit_like)
    stop = GracefulStop().install()
    try:
        os.kill(os.getpid(), signal.SIGUSR2)
        assert stop.requested and calls == []  # ours first: the loop checkpoints before handing over
        stop.chained_handler()(stop.signum, None)
        assert calls == [signal.SIGUSR2]
    finally:
        stop.uninstall()
        signal.signal(signal.SIGUSR2, previous)

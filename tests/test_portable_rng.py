"""Checkpoints move between devices: generator states saved on a GPU load on a CPU (and the other way round).

This machine has no GPU, so a GPU run's checkpoint is made the way one looks: a real CPU checkpoint whose agent and
buffer generator states are replaced by 16-byte CUDA (Philox: seed, offset) states, as torch writes them there.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import pytest
import torch

from rl_cli.rundir.checkpoint import load, save_atomic
from rl_cli.training.rng import STATE_BYTES, device_change_note, load_generator, save_generator, saved_device

from .conftest import algo_options, eval_cli, narrow, run_in_process, train_cli

RUN = ["env=pendulum", "total_steps=300", "learning_starts=100", "algo.batch_size=32", "eval.every=150",
       "eval.episodes=2", "log.every=100", "checkpoint.every=150", "log.progress=false", "threads=1",
       "seed=4"]  # and each algorithm's networks 32 wide (narrow)
NOTE = "note: resuming on cpu a checkpoint trained on cuda"


def cuda_state(seed: int, offset: int) -> torch.Tensor:
    """A CUDA generator's get_state(): its Philox seed and offset, two little-endian 64-bit integers."""
    return torch.frombuffer(bytearray(struct.pack("<QQ", seed, offset)), dtype=torch.uint8).clone()


def draws(generator: torch.Generator) -> torch.Tensor:
    return torch.randn(8, generator=generator)


def test_same_device_continues_the_stream_exactly_in_both_formats():
    source = torch.Generator().manual_seed(11)
    draws(source)
    saved, bare = save_generator(source), source.get_state()  # bare: a checkpoint from before the tagged format
    expected = draws(source)
    for state in (saved, bare):
        target = torch.Generator().manual_seed(0)
        assert load_generator(target, state) is True
        assert torch.equal(draws(target), expected)
    assert saved["device"] == "cpu" and saved["state"].numel() == STATE_BYTES["cpu"]


def test_a_cuda_state_seeds_a_cpu_generator_from_its_seed_and_offset():
    def after_load(state) -> torch.Tensor:
        target = torch.Generator()
        assert load_generator(target, state) is False  # the Philox stream cannot continue on a CPU
        return draws(target)

    first = after_load(cuda_state(123, 4096))
    assert torch.equal(after_load(cuda_state(123, 4096)), first)  # the same checkpoint resumes the same way
    assert torch.equal(after_load({"device": "cuda", "state": cuda_state(123, 4096)}), first)
    assert not torch.equal(after_load(cuda_state(123, 8192)), first)  # further along: another stream
    assert not torch.equal(after_load(cuda_state(124, 4096)), first)
    assert not torch.equal(draws(torch.Generator().manual_seed(123)), first)  # not the seed's stream restarted


def test_device_of_a_saved_state_and_the_resume_note():
    assert saved_device(cuda_state(1, 2)) == "cuda"
    assert saved_device(torch.Generator().get_state()) == "cpu"
    with pytest.raises(ValueError, match=r"100 bytes is neither a CPU \(5056 bytes\) nor a CUDA \(16 bytes\)"):
        saved_device(torch.zeros(100, dtype=torch.uint8))
    assert device_change_note(torch.Generator().get_state(), torch.device("cpu")) is None
    note = device_change_note(cuda_state(1, 2), torch.device("cpu"))
    assert note is not None and note.startswith(NOTE) and "\n" not in note
    back = device_change_note({"device": "cpu", "state": torch.Generator().get_state()}, torch.device("cuda"))
    assert back is not None and back.startswith("note: resuming on cuda a checkpoint trained on cpu")


def as_if_trained_on_cuda(source: Path, target: Path) -> Path:
    """Copy a run's newest checkpoint and its buffer with CUDA-format generator states (old bare format, as a GPU
    run writes them before this change) and a cuda device in its config."""
    (target / "checkpoints").mkdir(parents=True)
    step = sorted((source / "checkpoints").glob("step_*[0-9].pt"))[-1]
    state = load(step)
    state["agent"]["generator"] = cuda_state(5, 1024)
    state["config"]["device"] = "cuda"
    buffer = load(source / "checkpoints" / state["buffer_file"])
    buffer["generator"] = cuda_state(6, 64)
    save_atomic(buffer, target / "checkpoints" / state["buffer_file"])  # with its own checksum, as a GPU run's
    save_atomic(state, target / "checkpoints" / step.name)
    return target / "checkpoints" / step.name


@pytest.mark.parametrize("algo", [pytest.param(a, marks=() if a == "td3" else pytest.mark.slow) for a in algo_options()
                                  if a != "ddpg"])  # ddpg is a td3 configuration: td3's case covers its code
def test_a_gpu_checkpoint_evaluates_exports_and_resumes_on_cpu(algo, tmp_path):
    from rl_cli.commands.export import cli as export_entry

    noise = ["noise=none"] if algo == "sac" else []
    command = [*RUN, f"algo={algo}", *narrow(algo, 32), *noise]
    trained = train_cli(*command, f"hydra.run.dir={tmp_path / 'cpu'}")
    assert trained.returncode == 0, trained.stderr
    gpu = as_if_trained_on_cuda(tmp_path / "cpu", tmp_path / "gpu")
    with pytest.raises(RuntimeError):  # what rl-eval met before: a CUDA state does not fit a CPU generator
        torch.Generator().set_state(load(gpu)["agent"]["generator"])

    for name, checkpoint in (("cpu", tmp_path / "cpu" / "checkpoints" / gpu.name), ("gpu", gpu)):
        scored = eval_cli(f"checkpoint={checkpoint}", "episodes=2", f"out={tmp_path / name}.json")
        assert scored.returncode == 0, scored.stderr
    returns = [json.loads((tmp_path / f"{name}.json").read_text())["returns"] for name in ("cpu", "gpu")]
    assert returns[0] == returns[1]  # evaluation does not use the generators: the same policy, the same returns

    exported = run_in_process(lambda: export_entry(), "rl-export",
                              [f"checkpoint={gpu}", "format=torchscript", f"out={tmp_path / 'p.pt'}"])
    assert exported.returncode == 0, exported.stderr
    assert json.loads((tmp_path / "p.pt.json").read_text())["step"] == 300

    longer = [a if not a.startswith("total_steps=") else "total_steps=450" for a in command]
    resumed = train_cli(*longer, f"resume={gpu}", "device=cpu", f"hydra.run.dir={tmp_path / 'resumed'}")
    assert resumed.returncode == 0, resumed.stderr
    assert [line for line in resumed.stderr.splitlines() if line.startswith("note:")] == \
        [line for line in resumed.stderr.splitlines() if line.startswith(NOTE)]
    assert resumed.stderr.count(NOTE) == 1
    assert (tmp_path / "resumed" / "eval.csv").read_text().splitlines()[-1].startswith("450,")  # it went on
    newest = load(tmp_path / "resumed" / "checkpoints" / "last.pt")
    assert newest["agent"]["generator"]["device"] == "cpu"  # saved in the portable, tagged form

    same = train_cli(*longer, f"resume={tmp_path / 'cpu' / 'checkpoints' / gpu.name}",
                     f"hydra.run.dir={tmp_path / 'same'}")
    assert same.returncode == 0 and "note:" not in same.stderr

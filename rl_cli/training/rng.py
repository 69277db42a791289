"""Torch generator states that load on any device.

A torch generator's ``get_state()`` is in its device's own format: a CPU generator is a Mersenne Twister (5056
bytes), a CUDA one is Philox, whose whole state is a 64-bit seed and a 64-bit offset (16 bytes). Neither loads into
the other, so a checkpoint written on a GPU could not be evaluated, exported or resumed on a CPU machine.

Saved form: ``{"device": "cpu" | "cuda", "state": <uint8 tensor>}``. Loading on the same kind of device continues
the stream exactly. On another kind the saved stream cannot be continued (no CPU generator runs Philox), so the
generator is seeded from a hash of the saved state: deterministic (the same checkpoint resumes the same way each
time) and different for every saved state (two generators, or two points of one run, do not share a stream).
Checkpoints written before this format hold the bare tensor; its size says which device wrote it.
"""

from __future__ import annotations

import hashlib
from typing import Any

import torch

STATE_BYTES = {"cpu": 5056, "cuda": 16}  # MT19937 (624 words + position + normal cache); Philox seed + offset


def save_generator(generator: torch.Generator) -> dict[str, Any]:
    """The generator's state, tagged with the kind of device whose format it is in."""
    return {"device": generator.device.type, "state": generator.get_state()}


def saved_device(saved: Any) -> str:
    """The kind of device a saved generator state comes from ("cpu", "cuda", ...); ValueError if it says none."""
    if isinstance(saved, dict):
        device, state = str(saved.get("device")), saved.get("state")
    else:  # a bare state from before the tagged format: told apart by its size
        state = saved
        sizes = {n: kind for kind, n in STATE_BYTES.items()}
        device = sizes.get(state.numel()) if isinstance(state, torch.Tensor) else None
    if device in (None, "None") or not isinstance(state, torch.Tensor) or state.dtype != torch.uint8:
        size = f"{state.numel()} bytes" if isinstance(state, torch.Tensor) else type(state).__name__
        raise ValueError(f"a generator state of {size} is neither a CPU ({STATE_BYTES['cpu']} bytes) nor a CUDA "
                         f"({STATE_BYTES['cuda']} bytes) one")
    return device


def derived_seed(device: str, state: torch.Tensor) -> int:
    """A 64-bit seed that depends on every byte of a saved state (for a Philox state: on its seed and offset)."""
    digest = hashlib.blake2b(device.encode() + state.cpu().numpy().tobytes(), digest_size=8).digest()
    return int.from_bytes(digest, "little")


def load_generator(generator: torch.Generator, saved: Any) -> bool:
    """Restore a saved state into ``generator``; True if its stream continues exactly (same kind of device).

    Otherwise the generator is seeded from the saved state (see the module docstring) and False is returned.
    """
    device = saved_device(saved)
    state = saved["state"] if isinstance(saved, dict) else saved
    if device == generator.device.type:
        generator.set_state(state.cpu())
        return True
    generator.manual_seed(derived_seed(device, state))
    return False


def device_change_note(saved: Any, device: torch.device) -> str | None:
    """One line for a resume on another kind of device than the checkpoint's, None when it is the same."""
    source = saved_device(saved)
    if source == device.type:
        return None
    return (f"note: resuming on {device.type} a checkpoint trained on {source}: training continues from it, but "
            "its random streams (replay sampling, target noise, SAC's samples) differ from an uninterrupted run")

"""rl-export: a checkpoint's deterministic policy as one ONNX or TorchScript file, with its metadata beside it.

    rl-export run=outputs/runs/<run-dir> format=onnx
    rl-export run=outputs/runs/<run-dir> checkpoint=best format=torchscript out=policy.pt

The file holds the whole policy as training's evaluation runs it: the observation normaliser, the actor's
deterministic action (TD3/DDPG mu(s), SAC tanh(mean)) and the rescale to the env's action bounds. Input ``obs``
[batch, obs_dim] float32 (raw observations), output ``action`` [batch, act_dim] float32 (env actions); the batch
axis is dynamic. Before anything is renamed into place the written file is loaded back (onnxruntime,
torch.jit.load) and checked against the policy on random observations. ONNX needs the ``export`` extra.
"""

from __future__ import annotations

import importlib
import io
import json
import os
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rl_cli.commands.evaluate import (
    _finite_or_none,
    check_out_path,
    checkpoint_name,
    exit_on_error,
    parse_key_values,
    read_small_json,
    resolve_checkpoint,
)
from rl_cli.errors import ConfigError, WriteError
from rl_cli.rundir.atomic import temp_beside

FORMATS = {"onnx": ".onnx", "torchscript": ".pt"}
# the names that say a format: a file under another format's name would be opened as that format and fail
OTHER_SUFFIXES = {"onnx": (".onnx",), "torchscript": (".pt", ".pth", ".ts")}
ONNX_PACKAGES = ("onnx", "onnxruntime")
ONNX_OPSET = 17
INPUT, OUTPUT, BATCH = "obs", "action", "batch"
TOLERANCE = 1e-5  # max abs difference allowed between the written file and the policy it was made from


@dataclass
class ExportArgs:
    run: str | None = None  # a run directory; its checkpoints/<checkpoint>.pt is exported
    checkpoint: str = "last"  # last | best | a .pt file (alone, or relative to run)
    format: str | None = None  # onnx | torchscript
    out: str | None = None  # default <run>/export/<checkpoint>_step<N>.onnx (or .pt); <out>.json beside it


class ExportError(RuntimeError):
    """The written file does not compute what the policy computes; nothing was put in place."""


def parse_args(argv: list[str]) -> ExportArgs:
    args: ExportArgs = parse_key_values(argv, ExportArgs, __doc__ or "")
    if args.format not in FORMATS:
        given = "format is required" if args.format is None else f"format={args.format!r} is not allowed"
        raise ConfigError(f"{given}: must be one of {', '.join(FORMATS)}")
    if args.out is not None:
        out = Path(args.out)
        named = {suffix: name for name, suffixes in OTHER_SUFFIXES.items() if name != args.format
                 for suffix in suffixes}.get(out.suffix.lower())
        if named is not None:
            wanted = FORMATS[args.format]
            raise ConfigError(f"out={out}: a {out.suffix} name says {named}, but format={args.format} writes "
                              f"{wanted}: name it {out.with_suffix(wanted)} or give format={named}")
        check_out_path(out, is_export, "a file rl-export wrote")
        meta = metadata_path(out)
        if meta.exists() and not is_export(out):
            raise ConfigError(f"out={out}: its metadata would replace {meta}, which rl-export did not write; "
                              "it was left as it is; give a new file name")
    if args.format == "onnx":
        require_onnx()
    return args


def metadata_path(out: Path) -> Path:
    """The JSON beside an exported file: <out>.json."""
    return out.with_name(out.name + ".json")


def is_export(out: Path) -> bool:
    """Whether ``out`` is a file rl-export wrote (its metadata beside it names it), i.e. one a rerun may replace."""
    meta = read_small_json(metadata_path(out))
    return (out.is_file() and isinstance(meta, dict) and meta.get("file") == out.name
            and meta.get("format") in FORMATS and "checked_max_abs_diff" in meta)


def require_onnx() -> None:
    """ONNX export and its check need onnx and onnxruntime, an optional extra: say which one is missing."""
    for name in ONNX_PACKAGES:
        try:
            importlib.import_module(name)
        except ImportError as exc:
            raise ConfigError(f"format=onnx needs the '{name}' package, which is not installed: "
                              "pip install 'rl-cli[export]' (or: pip install onnx onnxruntime)") from exc


def write_onnx(module: Any, example: Any, path: Path) -> None:
    import torch

    with warnings.catch_warnings():  # the TorchScript-based exporter: needs onnx only, no onnxscript
        warnings.simplefilter("ignore")
        buffer = io.BytesIO()
        torch.onnx.export(module, (example,), buffer, input_names=[INPUT], output_names=[OUTPUT],
                          dynamic_axes={INPUT: {0: BATCH}, OUTPUT: {0: BATCH}}, opset_version=ONNX_OPSET,
                          dynamo=False)
    path.write_bytes(buffer.getvalue())  # Python's write: a full disk is an OSError, not an abort inside torch
    import onnx

    onnx.checker.check_model(str(path))


def run_onnx(path: Path, obs: np.ndarray) -> np.ndarray:
    import onnxruntime

    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return session.run([OUTPUT], {INPUT: obs})[0]


def write_torchscript(module: Any, example: Any, path: Path) -> None:
    import torch

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        traced = torch.jit.trace(module, example)
    buffer = io.BytesIO()
    torch.jit.save(traced, buffer)
    path.write_bytes(buffer.getvalue())  # Python's write: a full disk is an OSError, not an abort inside torch


def run_torchscript(path: Path, obs: np.ndarray) -> np.ndarray:
    import torch

    loaded = torch.jit.load(str(path), map_location="cpu")
    with torch.inference_mode():
        return loaded(torch.from_numpy(obs)).numpy()


WRITERS = {"onnx": (write_onnx, run_onnx), "torchscript": (write_torchscript, run_torchscript)}


def probe_observations(obs_dim: int, info_low: list[float], info_high: list[float]) -> np.ndarray:
    """Observations to check the written file on: batches of 1 and 63, spread over the space (or N(0, 3^2))."""
    rng = np.random.default_rng(0)
    low, high = np.asarray(info_low, np.float64), np.asarray(info_high, np.float64)
    obs = rng.normal(0.0, 3.0, size=(64, obs_dim))
    bounded = np.isfinite(low) & np.isfinite(high)
    obs[:, bounded] = rng.uniform(low[bounded], high[bounded], size=(64, int(bounded.sum())))
    return obs.astype(np.float32)


def export(args: ExportArgs) -> dict[str, Any]:
    """Write the model file and its JSON (temp files, checked, then renamed); returns the metadata written."""
    import torch

    from rl_cli.deployment.policy import policy_from_checkpoint

    path, run = resolve_checkpoint(args.run, args.checkpoint)
    policy = policy_from_checkpoint(path, "cpu")
    info = policy.info
    suffix = FORMATS[str(args.format)]
    default = run / "export" / f"{checkpoint_name(path, run)}_step{info.step}{suffix}"  # another run's: its name too
    out = Path(args.out) if args.out is not None else default
    meta_path = metadata_path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write, run_file = WRITERS[str(args.format)]
    probe = probe_observations(policy.obs_dim, info.obs_low, info.obs_high)
    temps = [temp_beside(p) for p in (out, meta_path)]
    try:
        write(policy.module, torch.zeros(2, policy.obs_dim), temps[0])
        expected = policy(probe)
        diff = max(float(np.max(np.abs(run_file(temps[0], batch) - expected[rows])))
                   for batch, rows in ((probe[:1], slice(0, 1)), (probe[1:], slice(1, None))))
        if not diff <= TOLERANCE:
            raise ExportError(f"the written {args.format} file differs from the policy by {diff:.3g} "
                              f"(allowed {TOLERANCE}); nothing was written")
        meta = {"format": args.format, "file": out.name, "input": INPUT, "output": OUTPUT, "batch_axis": BATCH,
                "dtype": "float32", **info.to_dict(), "checked_max_abs_diff": diff,
                **({"opset": ONNX_OPSET} if args.format == "onnx" else {})}
        temps[1].write_text(json.dumps(_finite_or_none(meta), indent=2, allow_nan=False) + "\n")
        os.replace(temps[0], out)
        os.replace(temps[1], meta_path)
    except WriteError:
        raise
    except OSError as exc:  # torch.jit.save and onnx write through file objects: the error carries no file name
        raise WriteError(f"cannot write {out}: {exc.strerror or exc}; nothing was written") from exc
    finally:
        for temp in temps:
            temp.unlink(missing_ok=True)
    return {**meta, "path": str(out), "json": str(meta_path)}


def cli(argv: list[str] | None = None) -> None:
    """Console entry for rl-export."""
    try:
        meta = export(parse_args(sys.argv[1:] if argv is None else argv))
    except KeyboardInterrupt:
        print("stopped by Ctrl-C; nothing was written", file=sys.stderr)
        sys.exit(130)
    except ExportError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(1)
    except Exception as exc:
        exit_on_error(exc)
    obs, act = meta["obs_shape"], meta["action_shape"]
    print(f"{meta['env']} {meta['algo']} step {meta['step']}: obs {obs} -> action {act} in "
          f"[{min(meta['action_low']):g}, {max(meta['action_high']):g}], {meta['format']} "
          f"(checked: max abs diff {meta['checked_max_abs_diff']:.2g})")
    print(f"policy: {meta['path']}")
    print(f"metadata: {meta['json']}")


if __name__ == "__main__":
    cli()

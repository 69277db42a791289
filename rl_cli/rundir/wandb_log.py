"""Reading back what W&B holds of a run: its local transaction log, ``<run dir>/wandb/*run-*-<id>/run-<id>.wandb``.

wandb-core writes every record there before it syncs (online) or instead of syncing (offline), so the file is
what the tracker holds, in either mode. A resumed run reads it to re-send the rows that a crash kept from reaching
it (rl_cli/rundir/trackers.py). The format is a LevelDB-style log: a 7-byte file header, then 32 KiB blocks of
chunks, each with a 7-byte header (a CRC-32 of its type byte and payload, its length, its type: a full record, or
the first, a middle or the last piece of one); each record is a ``wandb_internal_pb2.Record``. A torn or damaged
tail (a process killed mid-write) ends the reading: the records before it count, nothing after.
"""

from __future__ import annotations

import json
import struct
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

BLOCK = 32768
CHUNK_HEADER = 7
FILE_HEADER = 7  # b":W&B", a 2-byte magic, a version byte
FULL, FIRST, MIDDLE, LAST = 1, 2, 3, 4


def _chunks(data: bytes) -> Iterator[tuple[int, bytes]]:
    pos = FILE_HEADER
    while pos + CHUNK_HEADER <= len(data):
        left = BLOCK - pos % BLOCK
        if left < CHUNK_HEADER:  # the block's trailer: padding
            pos += left
            continue
        crc, length, kind = struct.unpack("<IHB", data[pos:pos + CHUNK_HEADER])
        if kind == 0:  # zeros: preallocated or padding to the block's end
            pos += left
            continue
        end = pos + CHUNK_HEADER + length
        payload = data[pos + CHUNK_HEADER:end]
        if end > len(data) or kind not in (FULL, FIRST, MIDDLE, LAST) or zlib.crc32(bytes([kind]) + payload) != crc:
            return  # a torn or damaged tail
        yield kind, payload
        pos = end


def records(path: Path) -> Iterator[Any]:
    """The decoded records of one run file, in order, up to its first torn or unreadable one."""
    from google.protobuf.message import DecodeError
    from wandb.proto import wandb_internal_pb2

    data = path.read_bytes()
    if not data.startswith(b":W&B"):
        return
    pieces = b""
    for kind, payload in _chunks(data):
        pieces = payload if kind in (FULL, FIRST) else pieces + payload
        if kind in (FULL, LAST):
            record = wandb_internal_pb2.Record()
            try:
                record.ParseFromString(pieces)
            except DecodeError:
                return
            yield record
            pieces = b""


def history(path: Path) -> Iterator[dict[str, Any]]:
    """Every ``run.log`` row the run file holds, as {key: value}."""
    for record in records(path):
        if record.WhichOneof("record_type") == "history":
            yield {"/".join(item.nested_key) or item.key: json.loads(item.value_json) for item in record.history.item}


def run_files(run_dir: Path, run_id: str) -> list[Path]:
    """The run files of one W&B run id under a run directory: one per process that ran it (offline or online)."""
    return sorted(Path(run_dir).glob(f"wandb/*run-*-{run_id}/run-{run_id}.wandb"))

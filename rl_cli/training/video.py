"""Episode videos: mp4 files (imageio + its bundled ffmpeg) and animated GIFs for TensorBoard's image tab."""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np

from rl_cli.rundir.atomic import partial_beside


def write_mp4(frames: list[np.ndarray], path: Path, fps: int) -> Path:
    """H.264 mp4 of uint8 (H, W, 3) frames; written beside and renamed, so no half file is left on failure."""
    import imageio.v2 as imageio

    if not frames:
        raise ValueError("no frames to write")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = partial_beside(path, ".mp4")
    try:
        with imageio.get_writer(partial, fps=fps, codec="libx264", macro_block_size=1,
                                ffmpeg_log_level="error", pixelformat="yuv420p") as writer:
            for frame in frames:
                writer.append_data(np.ascontiguousarray(frame))
        os.replace(partial, path)
    finally:
        partial.unlink(missing_ok=True)
    return path


def gif_bytes(frames: list[np.ndarray], fps: int) -> bytes:
    """An animated GIF, the encoding TensorBoard plays in its Images tab."""
    from PIL import Image

    images = [Image.fromarray(np.ascontiguousarray(frame)) for frame in frames]
    buffer = io.BytesIO()
    images[0].save(buffer, format="GIF", save_all=True, append_images=images[1:],
                   duration=max(1, round(1000 / fps)), loop=0)
    return buffer.getvalue()

"""An H.264 MP4 from the drawn PNGs (imageio-ffmpeg's ffmpeg), written under a temporary
name and renamed when complete."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from hybridfluid.io.atomic import atomic_path

from .options import RenderError, RenderOptions

#: H.264 quality (constant rate factor: 0 lossless .. 51 worst; 18 looks lossless to most).
MP4_CRF = 18


def write_mp4(
    out: Path, frames: Iterator[tuple[int, bytes]], options: RenderOptions, fps: float, bar: Any
) -> None:
    """Encode the PNGs into an H.264 MP4 at ``out`` (a temporary name, renamed when done)."""
    try:
        import imageio.v3 as iio
        import imageio_ffmpeg
    except ImportError:
        raise RenderError(
            "an .mp4 --out needs imageio and imageio-ffmpeg: pip install imageio imageio-ffmpeg"
        ) from None
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out) as tmp:
        writer = imageio_ffmpeg.write_frames(
            str(tmp),
            (options.width, options.height),
            fps=fps,
            codec="libx264",
            pix_fmt_in="rgb24",
            pix_fmt_out="yuv420p",
            quality=None,  # the rate factor below instead
            macro_block_size=2,  # even sizes only (checked): never a rescale
            output_params=["-crf", str(MP4_CRF), "-movflags", "+faststart", "-f", "mp4"],
        )
        writer.send(None)
        try:
            for _index, png in frames:
                rgb = iio.imread(png, extension=".png")[..., :3]
                writer.send(np.ascontiguousarray(rgb, dtype=np.uint8))
                bar.update(1)
        finally:
            writer.close()  # ffmpeg finishes the file (or is stopped on an error)

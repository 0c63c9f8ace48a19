"""Episode videos: side-by-side panels written with OpenCV's VideoWriter, atomically."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np


def side_by_side(panels: Sequence[np.ndarray], height: int | None = None) -> np.ndarray:
    """Concatenate (H_i, W_i, 3) uint8 RGB panels horizontally, each resized to a common height."""
    if not panels:
        raise ValueError("side_by_side: no panels")
    h = height or max(p.shape[0] for p in panels)
    out = []
    for p in panels:
        if p.shape[0] != h:
            p = cv2.resize(p, (round(p.shape[1] * h / p.shape[0]), h), interpolation=cv2.INTER_NEAREST)
        out.append(p)
    return np.concatenate(out, axis=1)


def write_video(path: str | Path, frames: Sequence[np.ndarray], fps: int = 10) -> Path:
    """Write RGB uint8 frames (all the same (H, W, 3)) to an mp4 (mp4v codec); temp file + rename."""
    path = Path(path)
    if len(frames) == 0:
        raise ValueError(f"write_video {path}: no frames")
    h, w = frames[0].shape[:2]
    path.parent.mkdir(parents=True, exist_ok=True)
    # the temp name keeps the .mp4 suffix: VideoWriter chooses the container from it
    fd, tmp = tempfile.mkstemp(suffix=".mp4", prefix=f".{path.stem}.", dir=path.parent)
    os.close(fd)
    writer = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    try:
        if not writer.isOpened():
            raise RuntimeError(f"write_video {path}: OpenCV could not open an mp4v writer")
        for f in frames:
            if f.shape != (h, w, 3) or f.dtype != np.uint8:
                raise ValueError(f"write_video {path}: frames must all be ({h}, {w}, 3) uint8, got {f.shape} {f.dtype}")
            writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    except BaseException:
        writer.release()
        os.unlink(tmp)
        raise
    writer.release()
    os.replace(tmp, path)
    return path

"""Episode videos: real | goal [| imagined] panels, each upscaled to a visible size, written with OpenCV's
VideoWriter, atomically."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from ddpwm.utils.io import atomic_path

#: the smallest panel side of a video frame (the envs render 16-224 px)
MIN_PANEL_PX = 256


def upscale(img: np.ndarray, min_size: int = MIN_PANEL_PX) -> np.ndarray:
    """(H, W, 3) -> nearest-neighbour upscaled by the smallest integer factor that makes both sides >= min_size
    (pixels stay sharp squares; a panel already that large is returned as it is)."""
    factor = max(1, math.ceil(min_size / min(img.shape[:2])))
    return img if factor == 1 else img.repeat(factor, axis=0).repeat(factor, axis=1)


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


def episode_frame(panels: Sequence[np.ndarray], min_size: int = MIN_PANEL_PX) -> np.ndarray:
    """One video frame: the panels (real, goal, optionally the decoded imagined frame) each upscaled to at least
    ``min_size`` px, side by side at the height of the first."""
    big = [upscale(p, min_size) for p in panels]
    return side_by_side(big, height=big[0].shape[0])


def write_video(path: str | Path, frames: Sequence[np.ndarray], fps: int = 10) -> Path:
    """Write RGB uint8 frames (all the same (H, W, 3)) to an mp4 (mp4v codec), atomically; returns ``path``."""
    path = Path(path)
    if len(frames) == 0:
        raise ValueError(f"write_video {path}: no frames")
    h, w = frames[0].shape[:2]
    # VideoWriter picks the container from the file's suffix: the temp file keeps ".mp4"
    with atomic_path(path, keep_suffix=True) as tmp:
        writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
        try:
            if not writer.isOpened():
                raise RuntimeError(f"write_video {path}: OpenCV could not open an mp4v writer")
            for f in frames:
                if f.shape != (h, w, 3) or f.dtype != np.uint8:
                    raise ValueError(f"write_video {path}: frames must all be ({h}, {w}, 3) uint8, got {f.shape} {f.dtype}")
                writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
        finally:
            writer.release()
    return path

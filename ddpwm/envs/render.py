"""OpenCV drawing helpers shared by the planar tasks.

Frames are RGB ``uint8`` arrays (OpenCV does not care about channel order, so colours are given as RGB).
Shapes are drawn with sub-pixel precision (OpenCV's fixed-point ``shift``) and anti-aliased edges, so an
object moving by a fraction of a pixel changes the frame, as it does in the references' 512-px-then-resize
renders, at a fraction of their cost.
"""

from __future__ import annotations

import os
from typing import Sequence

import cv2
import numpy as np

from ddpwm.utils.io import atomic_write

#: fractional bits of OpenCV's fixed-point coordinates (1/16 px)
SHIFT = 4
_ONE = float(1 << SHIFT)


def fixed_point(points: np.ndarray) -> np.ndarray:
    """Pixel coordinates (..., 2) float -> OpenCV fixed-point int32 (..., 2) with ``SHIFT`` fractional bits."""
    return np.rint(np.asarray(points, dtype=np.float64) * _ONE).astype(np.int32)


def fill_polygons(img: np.ndarray, polygons: Sequence[np.ndarray], color: tuple[int, int, int]) -> None:
    """Fill convex or simple polygons given in pixel coordinates (each (N, 2) float), anti-aliased, in place."""
    cv2.fillPoly(img, [fixed_point(p) for p in polygons], color, lineType=cv2.LINE_AA, shift=SHIFT)


def outline_polygons(
    img: np.ndarray, polygons: Sequence[np.ndarray], color: tuple[int, int, int], thickness: int
) -> None:
    """Draw closed polygon outlines (pixel coordinates), anti-aliased, in place."""
    cv2.polylines(img, [fixed_point(p) for p in polygons], True, color, thickness, cv2.LINE_AA, SHIFT)


def fill_circle(img: np.ndarray, center: Sequence[float], radius: float, color: tuple[int, int, int]) -> None:
    """Fill a disc at a sub-pixel ``center`` (x, y) with sub-pixel ``radius`` (pixels), anti-aliased, in place."""
    c = (int(round(center[0] * _ONE)), int(round(center[1] * _ONE)))
    cv2.circle(img, c, int(round(radius * _ONE)), color, -1, cv2.LINE_AA, SHIFT)


def image_grid(rows: Sequence[Sequence[np.ndarray]], pad: int = 4, fill: int = 255) -> np.ndarray:
    """Tile equally sized (H, W, 3) uint8 images into one (R*(H+pad)+pad, C*(W+pad)+pad, 3) picture."""
    if not rows or not rows[0]:
        raise ValueError("image_grid: need at least one row with one image")
    h, w = rows[0][0].shape[:2]
    ncols = max(len(r) for r in rows)
    out = np.full((len(rows) * (h + pad) + pad, ncols * (w + pad) + pad, 3), fill, dtype=np.uint8)
    for i, row in enumerate(rows):
        for j, im in enumerate(row):
            if im.shape != (h, w, 3):
                raise ValueError(f"image_grid: image ({i}, {j}) has shape {im.shape}, expected {(h, w, 3)}")
            y, x = pad + i * (h + pad), pad + j * (w + pad)
            out[y : y + h, x : x + w] = im
    return out


def write_png(path: str | os.PathLike, rgb: np.ndarray) -> None:
    """Write an RGB uint8 image as PNG atomically (``ddpwm.utils.io.atomic_write``)."""
    ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError(f"could not encode PNG for {os.fspath(path)}")
    with atomic_write(path, "wb") as f:
        f.write(buf.tobytes())

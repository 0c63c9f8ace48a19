"""Ground-truth change labels for the Dynamic Localizer: one label per 2x2 sub-patch of every patch.

Pixel mode (the reference's default): images scaled to [-1, 1] (DINO-WM's normalisation) at the encoder
resolution, squared pixel difference summed over channels, averaged over each sub-patch cell (on 196 px with a
14x14 patch grid: 7x7 cells -> a 28x28 map), square root, threshold (0.1 by default).
Feature mode: L2 norm of the visual-token difference of each patch, threshold (45 by default); a patch's four
sub-patch labels are then equal.

Layout: label ``(i, p * 2 + q)`` is sub-patch ``(p, q)`` (row p, column q) of patch ``i`` (row-major patches).
The official release reshapes the 28x28 map with ``.view(B, 196, 4)``, which takes 1x4 runs of a row instead of
each patch's 2x2 block; here the map is split into (grid, 2, grid, 2) blocks first.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def _to_signed_unit(images: torch.Tensor) -> torch.Tensor:
    """uint8 in [0, 255] or float in [0, 1] -> float in [-1, 1]."""
    x = images.float() / 255.0 if images.dtype == torch.uint8 else images.float()
    return x * 2.0 - 1.0


def subpatch_change_magnitude(prev: torch.Tensor, nxt: torch.Tensor, grid: int, image_size: int | None = None):
    """Pixel change per sub-patch: (*, 3, H, W) images -> (*, grid*grid, 4) float.

    prev, nxt: uint8 or float in [0, 1]; resized (bilinear, antialiased) to ``image_size`` when given and
    different from H. The value of sub-patch cell c is sqrt(mean over the cell of sum_ch (nxt - prev)^2).
    """
    if prev.shape != nxt.shape or prev.dim() < 3:
        raise ValueError(f"prev {tuple(prev.shape)} and nxt {tuple(nxt.shape)} must be equal (*, 3, H, W) images")
    lead, (C, H, W) = prev.shape[:-3], prev.shape[-3:]
    a = _to_signed_unit(prev.reshape(-1, C, H, W))
    b = _to_signed_unit(nxt.reshape(-1, C, H, W))
    if image_size is not None and (H, W) != (image_size, image_size):
        size = (image_size, image_size)
        a = F.interpolate(a, size=size, mode="bilinear", antialias=True, align_corners=False)
        b = F.interpolate(b, size=size, mode="bilinear", antialias=True, align_corners=False)
    diff = (b - a).pow(2).sum(dim=1, keepdim=True)  # (M, 1, S, S)
    cells = F.adaptive_avg_pool2d(diff, 2 * grid).sqrt()  # (M, 1, 2g, 2g)
    # (M, 2g, 2g) -> (M, g, 2, g, 2): rows (patch row, p), cols (patch col, q) -> (M, g, g, p, q)
    blocks = cells.view(-1, grid, 2, grid, 2).permute(0, 1, 3, 2, 4)
    return blocks.reshape(*lead, grid * grid, 4)


def patch_change_magnitude(prev: torch.Tensor, nxt: torch.Tensor, grid: int, image_size: int | None = None):
    """Pixel change per whole patch: (*, 3, H, W) images -> (*, grid*grid) float, sqrt(mean over the patch of
    sum_ch (nxt - prev)^2). The patch-level baseline of Table 7: one value averaged over a patch, so a change
    that covers a small part of it is diluted below the threshold."""
    mag = subpatch_change_magnitude(prev, nxt, grid, image_size)  # (*, N, 4) square roots of cell means
    return mag.pow(2).mean(dim=-1).sqrt()  # the 4 cells are equal-sized: their mean is the patch mean


def subpatch_change_labels(
    prev: torch.Tensor,
    nxt: torch.Tensor,
    grid: int,
    mode: str = "pixel",
    threshold: float | None = None,
    image_size: int | None = None,
    granularity: str = "subpatch",
) -> torch.Tensor:
    """Binary change labels (*, N, 4) float in {0, 1}, N = grid * grid.

    mode="pixel": prev/nxt are (*, 3, H, W) images (see ``subpatch_change_magnitude``), threshold default 0.1.
    mode="feature": prev/nxt are visual tokens (*, N, Dv); a patch is changed where ||nxt - prev||_2 exceeds the
    threshold (default 45), and all four of its sub-patches carry that label.
    granularity="patch" (pixel mode): the patch-level baseline of Table 7 — the change is averaged over the whole
    patch (``patch_change_magnitude``) and all four sub-patch labels carry the patch's label.
    """
    if granularity not in ("subpatch", "patch"):
        raise ValueError(f"labels granularity must be 'subpatch' or 'patch', got {granularity!r}")
    if mode == "pixel":
        thr = 0.1 if threshold is None else threshold
        if granularity == "patch":
            changed = patch_change_magnitude(prev, nxt, grid, image_size) > thr  # (*, N)
            return changed.unsqueeze(-1).expand(*changed.shape, 4).float()
        mag = subpatch_change_magnitude(prev, nxt, grid, image_size)
        return (mag > thr).float()
    if mode == "feature":
        if prev.shape != nxt.shape or prev.shape[-2] != grid * grid:
            raise ValueError(
                f"feature labels need equal (*, {grid * grid}, D) tokens, got {tuple(prev.shape)} / {tuple(nxt.shape)}"
            )
        changed = (nxt.float() - prev.float()).norm(dim=-1) > (45.0 if threshold is None else threshold)  # (*, N)
        return changed.unsqueeze(-1).expand(*changed.shape, 4).float()
    raise ValueError(f"labels mode must be 'pixel' or 'feature', got {mode!r}")

"""The MPC objective (DINO-WM's last-frame goal cost) and DDP-WM's sparse MPC cost mask (Eq. 4).

``goal_cost`` scores predicted last frames against the goal embedding:
``MSE(visual tokens) + alpha * MSE(proprio)``. With a patch mask the visual MSE only runs over the task-relevant
patches, those where the current and goal images differ (``cost_mask``).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F


def goal_cost(
    z_pred_last: dict[str, torch.Tensor],
    z_goal: dict[str, torch.Tensor],
    patch_mask: torch.Tensor | None = None,
    alpha: float = 1.0,
    mask_norm: str = "masked",
) -> torch.Tensor:
    """Cost of each predicted last frame against its goal; returns (M,).

    Args:
        z_pred_last: ``visual`` (M, N, D) and ``proprio`` (M, Dp) of the last predicted frame.
        z_goal: the goal embedding, same keys, batch M or broadcastable to it (e.g. (1, N, D)).
        patch_mask: (M, N) bool, or broadcastable; True where the cost counts (Eq. 4). ``None``: all patches.
        alpha: weight of the proprio MSE (DINO-WM: 1 Push-T and Wall, 0 PointMaze).
        mask_norm: what the masked squared error is divided by: ``"all"``, the N patches (Eq. 4 as written: the
            MSE of the masked tensors), or ``"masked"``, the |M| masked patches (the mean over the task-relevant
            patches). Within one decision the two differ by the constant N / |M|; across them, and against the
            proprio term, ``"masked"`` keeps ``alpha`` meaning what it means for the dense cost.

    A row whose mask is empty falls back to all patches (current and goal look the same: the dense cost is then
    the only signal left).
    """
    if mask_norm not in ("all", "masked"):
        raise ValueError(f"goal_cost: mask_norm must be 'all' (Eq. 4) or 'masked', got {mask_norm!r}")
    sq = (z_pred_last["visual"] - z_goal["visual"]).pow(2).mean(dim=-1)  # (M, N)
    if patch_mask is None:
        visual = sq.mean(dim=-1)  # (M,)
    else:
        mask = patch_mask.to(torch.bool).expand_as(sq)  # (M, N)
        empty = ~mask.any(dim=-1, keepdim=True)  # (M, 1)
        mask = mask | empty
        denom = mask.sum(dim=-1) if mask_norm == "masked" else sq.shape[-1]
        visual = (sq * mask).sum(dim=-1) / denom  # (M,)
    if alpha == 0.0:
        return visual
    proprio = (z_pred_last["proprio"] - z_goal["proprio"]).pow(2).mean(dim=-1)  # (M,)
    return visual + alpha * proprio


def _as_float_images(img: torch.Tensor | np.ndarray) -> torch.Tensor:
    """(B, H, W, 3) uint8 or float images -> (B, 3, H, W) float in [0, 1]."""
    x = torch.as_tensor(img)
    if x.ndim != 4 or x.shape[-1] != 3:
        raise ValueError(f"cost_mask: images must have shape (B, H, W, 3), got {tuple(x.shape)}")
    x = x.permute(0, 3, 1, 2)
    return x.float() / 255.0 if x.dtype == torch.uint8 else x.float()


def cost_mask(
    current_img: torch.Tensor | np.ndarray,
    goal_img: torch.Tensor | np.ndarray,
    grid: int,
    threshold: float,
    dilation: int,
) -> torch.Tensor:
    """The sparse MPC cost mask M_task of Eq. 4: the patches where the current and goal images differ.

    Args:
        current_img, goal_img: (B, H, W, 3) images, uint8 or float in [0, 1] (what the envs render).
        grid: the encoder's patch grid side (``sqrt(num_patches)``, 14 for ViT-S/14 at 196 px).
        threshold: a patch differs when the root mean over its pixels of the squared RGB difference
            (``sqrt(mean ||delta rgb||^2)``, RGB in [0, 1]) exceeds this; 0.1 is about 1 % of the patch
            changing to a fully different colour.
        dilation: grow the mask by this many patches in each direction (a moved object also changes the
            features of its neighbours through self-attention).

    Returns:
        (B, grid * grid) bool, row-major patches as the encoder orders its tokens.
    """
    cur, goal = _as_float_images(current_img), _as_float_images(goal_img)
    if cur.shape != goal.shape:
        raise ValueError(f"cost_mask: current {tuple(cur.shape)} and goal {tuple(goal.shape)} images differ in shape")
    if dilation < 0:
        raise ValueError(f"cost_mask: dilation must be >= 0, got {dilation}")
    diff = (cur - goal).pow(2).sum(dim=1, keepdim=True)  # (B, 1, H, W)
    # adaptive pooling handles image sides that are not a multiple of the grid (e.g. 224 px on a 14 grid)
    per_patch = F.adaptive_avg_pool2d(diff, grid).sqrt()  # (B, 1, grid, grid)
    mask = (per_patch > threshold).float()
    if dilation > 0:
        mask = F.max_pool2d(mask, kernel_size=2 * dilation + 1, stride=1, padding=dilation)
    return mask.flatten(1) > 0.5  # (B, grid * grid)

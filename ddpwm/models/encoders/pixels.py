"""Raw pixel patches as the observation model: each token is its patch's pixels (kind ``pixels``).

The encoder without weights: the frame, resized to ``image_size`` and normalised as every encoder's input
(DINO-WM's transform, [-1, 1]), cut into non-overlapping ``patch_size`` patches in the row-major token order of a
patch encoder: (B, 3, H, W) -> (B, N, 3 * p * p). Nothing is learned, so nothing about the world is assumed: the
planning cost is the pixel MSE, which orders the deformable tasks' Chamfer distance better than our
self-supervised ViT does (docs/reproduction.md, "The observation model at the paper's token geometry"), and every
change of a token is a change of its patch's pixels (the sparse premise holds by construction).
"""

from __future__ import annotations

from typing import Any

import torch

from ddpwm.models.encoders.base import ObservationEncoder, register_encoder, unfold_patches


class PixelPatchEncoder(ObservationEncoder):
    """Frozen by construction (no parameters): normalised images (B, 3, S, S) -> patches (B, N, 3*p*p)."""

    def __init__(self, image_size: int = 64, patch_size: int = 8, normalize: str = "dino_wm") -> None:
        super().__init__(image_size, patch_size, 3 * patch_size * patch_size, normalize, "float32")
        self.name = f"pixels-{image_size}px-p{patch_size}"

    def features(self, x: torch.Tensor) -> torch.Tensor:
        return unfold_patches(x, self.patch_size)  # (B, N, 3*p*p)


@register_encoder("pixels")
def build_pixel_encoder(cfg: Any) -> PixelPatchEncoder:
    """Builder of encoder kind ``pixels``: ``image_size``, ``patch_size``, ``normalize``. It has no weights, so a
    checkpoint given to it (``encoder.ckpt``) is refused rather than ignored."""
    get = cfg.get if hasattr(cfg, "get") else lambda k, d=None: getattr(cfg, k, d)
    if get("ckpt"):
        raise ValueError(f"encoder.kind=pixels has no weights, but encoder.ckpt={get('ckpt')!r} was given: "
                         "pass encoder.ckpt=null")
    if (get("dtype") or "float32") != "float32":
        raise ValueError(f"encoder.kind=pixels computes nothing to autocast: encoder.dtype={get('dtype')!r}, "
                         "expected 'float32'")
    return PixelPatchEncoder(int(get("image_size", 64)), int(get("patch_size", 8)),
                             get("normalize", "dino_wm") or "dino_wm")

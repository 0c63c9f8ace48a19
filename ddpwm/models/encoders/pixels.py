"""Raw pixel patches as the observation model: each token is its patch's pixels (kind ``pixels``).

The encoder without weights: the frame, resized to ``image_size`` and normalised as every encoder's input
(DINO-WM's transform, [-1, 1]), cut into non-overlapping ``patch_size`` patches in the row-major token order of a
patch encoder: (B, 3, H, W) -> (B, N, 3 * p * p). Nothing is learned, so nothing about the world is assumed: the
planning cost is the pixel MSE, which orders the deformable tasks' Chamfer distance better than our
self-supervised ViT does (docs/reproduction.md, "The observation model at the paper's token geometry"), and every
change of a token is a change of its patch's pixels (the sparse premise holds by construction).

``blur_sigma`` > 0 appends to each token the mean colour of its patch in a Gaussian-blurred copy of the frame
(sigma in pixels of ``image_size``), scaled by ``blur_weight * patch_size``: its squared error then counts
``blur_weight ** 2`` times per pixel what a raw pixel's does. Raw pixel MSE is flat once two objects no longer
overlap (a rope moved past its own width costs the same as one moved across the table); the blurred copy still
overlaps there, so the cost keeps falling as the object approaches its goal, while the token's change stays in
and around the patches whose pixels changed.
"""

from __future__ import annotations

import math
from typing import Any

import torch
import torch.nn.functional as F

from ddpwm.models.encoders.base import ObservationEncoder, register_encoder, unfold_patches


def gaussian_blur(x: torch.Tensor, sigma: float) -> torch.Tensor:
    """(B, C, H, W) -> the same blurred by a Gaussian of std ``sigma`` pixels (separable, radius ceil(3 sigma),
    edges replicated). Written here because torchvision is not a dependency; it runs in-graph on x's device."""
    r = math.ceil(3 * sigma)
    t = torch.arange(-r, r + 1, dtype=x.dtype, device=x.device)
    k = torch.exp(-(t**2) / (2 * sigma**2))
    k = (k / k.sum()).repeat(x.shape[1], 1, 1, 1)  # (C, 1, 1, 2r + 1)
    x = F.conv2d(F.pad(x, (r, r, 0, 0), mode="replicate"), k, groups=x.shape[1])
    return F.conv2d(F.pad(x, (0, 0, r, r), mode="replicate"), k.transpose(2, 3), groups=x.shape[1])


class PixelPatchEncoder(ObservationEncoder):
    """Frozen by construction (no parameters): normalised images (B, 3, S, S) -> patches (B, N, 3*p*p), plus 3
    dims of the blurred frame's patch mean when ``blur_sigma`` > 0 (module docstring)."""

    def __init__(self, image_size: int = 64, patch_size: int = 8, normalize: str = "dino_wm",
                 blur_sigma: float = 0.0, blur_weight: float = 1.0) -> None:
        if not (blur_sigma >= 0 and blur_weight > 0):
            raise ValueError(f"encoder.blur_sigma={blur_sigma!r} must be >= 0 and encoder.blur_weight="
                             f"{blur_weight!r} > 0")
        dim = 3 * patch_size * patch_size + (3 if blur_sigma else 0)
        super().__init__(image_size, patch_size, dim, normalize, "float32")
        self.blur_sigma, self.blur_weight = float(blur_sigma), float(blur_weight)
        self.name = f"pixels-{image_size}px-p{patch_size}" + (f"-blur{blur_sigma:g}w{blur_weight:g}"
                                                               if blur_sigma else "")

    def features(self, x: torch.Tensor) -> torch.Tensor:
        z = unfold_patches(x, self.patch_size)  # (B, N, 3*p*p)
        if not self.blur_sigma:
            return z
        blurred = F.avg_pool2d(gaussian_blur(x, self.blur_sigma), self.patch_size)  # (B, 3, S/p, S/p)
        coarse = blurred.flatten(2).transpose(1, 2) * (self.blur_weight * self.patch_size)  # (B, N, 3)
        return torch.cat([z, coarse], -1)  # (B, N, 3*p*p + 3)


@register_encoder("pixels")
def build_pixel_encoder(cfg: Any) -> PixelPatchEncoder:
    """Builder of encoder kind ``pixels``: ``image_size``, ``patch_size``, ``normalize``, ``blur_sigma``,
    ``blur_weight`` (absent in configs written before them: no blur). It has no weights, so a
    checkpoint given to it (``encoder.ckpt``) is refused rather than ignored."""
    get = cfg.get if hasattr(cfg, "get") else lambda k, d=None: getattr(cfg, k, d)
    if get("ckpt"):
        raise ValueError(f"encoder.kind=pixels has no weights, but encoder.ckpt={get('ckpt')!r} was given: "
                         "pass encoder.ckpt=null")
    if (get("dtype") or "float32") != "float32":
        raise ValueError(f"encoder.kind=pixels computes nothing to autocast: encoder.dtype={get('dtype')!r}, "
                         "expected 'float32'")
    return PixelPatchEncoder(int(get("image_size", 64)), int(get("patch_size", 8)),
                             get("normalize", "dino_wm") or "dino_wm", float(get("blur_sigma", 0) or 0),
                             float(get("blur_weight", 1) or 1))

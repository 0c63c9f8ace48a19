"""A small pixel decoder, patch tokens -> image, for rollout pictures and the pixel-error metric.

Shaped like DINO-WM's VQ-VAE decoder with quantisation off: per stage a 3x3 conv, residual blocks, then two
stride-2 transposed convs (x4); two stages take the 14 x 14 token grid to 224 px. Trained on detached frozen
features (the world model never sees its gradient). Images are in DINO-WM's [-1, 1] units.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass
class DecoderConfig:
    in_dim: int = 384  # visual token dim
    channel: int = 384
    res_blocks: int = 4
    res_channel: int = 128
    stages: int = 2  # each upsamples x4: 14 -> 56 -> 224

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


class ResBlock(nn.Module):
    """x + Conv1x1(ReLU(Conv3x3(ReLU(x))))."""

    def __init__(self, channel: int, res_channel: int):
        super().__init__()
        self.conv1 = nn.Conv2d(channel, res_channel, 3, padding=1)
        self.conv2 = nn.Conv2d(res_channel, channel, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


class DecoderStage(nn.Module):
    """(B, c_in, s, s) -> (B, c_out, 4s, 4s)."""

    def __init__(self, c_in: int, c_out: int, cfg: DecoderConfig):
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(c_in, cfg.channel, 3, padding=1),
            *(ResBlock(cfg.channel, cfg.res_channel) for _ in range(cfg.res_blocks)),
            nn.ReLU(),
            nn.ConvTranspose2d(cfg.channel, cfg.channel // 2, 4, stride=2, padding=1),
            nn.ReLU(),
            nn.ConvTranspose2d(cfg.channel // 2, c_out, 4, stride=2, padding=1),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(x)


class Decoder(nn.Module):
    def __init__(self, cfg: DecoderConfig):
        super().__init__()
        self.cfg = cfg
        outs = [cfg.in_dim] * (cfg.stages - 1) + [3]
        ins = [cfg.in_dim] * cfg.stages
        self.stages = nn.Sequential(*(DecoderStage(i, o, cfg) for i, o in zip(ins, outs)))

    def output_size(self, grid: int) -> int:
        return grid * 4**self.cfg.stages

    def forward(self, visual: torch.Tensor) -> torch.Tensor:
        """visual (B, N, Dv) patch tokens -> image (B, 3, 4^stages * g, 4^stages * g) in [-1, 1] units."""
        B, N, D = visual.shape
        g = int(round(N**0.5))
        if g * g != N:
            raise ValueError(f"decoder needs a square token grid, got N={N}")
        x = visual.transpose(1, 2).reshape(B, D, g, g)  # (B, Dv, g, g)
        return self.stages(x)


def images_to_target(images: torch.Tensor, size: int) -> torch.Tensor:
    """(B, 3, H, W) uint8 or float in [0, 1] -> float (B, 3, size, size) in [-1, 1], the decoder's target."""
    x = images.float() / 255.0 if images.dtype == torch.uint8 else images.float()
    if x.shape[-2:] != (size, size):
        x = F.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    return x * 2.0 - 1.0


def to_uint8(decoded: torch.Tensor) -> torch.Tensor:
    """Decoder output in [-1, 1] units -> uint8 images (B, 3, H, W)."""
    return ((decoded.clamp(-1, 1) + 1.0) * 127.5).round().to(torch.uint8)

"""Frozen observation encoders: images -> patch tokens (B, N, D), one interface and a registry of kinds.

- :mod:`.base`: ``ObservationEncoder`` (preprocessing, freezing, ``cache_key``), ``register_encoder``,
  ``build_encoder``;
- :mod:`.dinov2`: kind ``dinov2`` (DINOv2 ViT-S/14; ``pretrained=false`` is the seeded random stand-in);
- :mod:`.ssl`: kind ``ssl`` (also accepted as ``pretrained``), our self-supervised ViT from its checkpoint;
- :mod:`.pixels`: kind ``pixels``, raw pixel patches (no weights).
"""

from ddpwm.models.encoders.base import ENCODERS, ObservationEncoder, build_encoder, register_encoder
from ddpwm.models.encoders.dinov2 import DinoV2Config, DinoV2Encoder
from ddpwm.models.encoders.pixels import PixelPatchEncoder
from ddpwm.models.encoders.ssl import SSLEncoderConfig, SSLViT

__all__ = ["ENCODERS", "DinoV2Config", "DinoV2Encoder", "ObservationEncoder", "PixelPatchEncoder", "SSLEncoderConfig", "SSLViT",
           "build_encoder", "register_encoder"]

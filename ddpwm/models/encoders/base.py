"""What every observation encoder shares: the interface, preprocessing, freezing, the cache key, the registry.

An encoder maps images to patch tokens: ``forward(images)`` takes (B, 3, H, W) uint8 or float in [0, 1] at any
size, resizes them to ``image_size``, normalises them and returns the patch tokens (B, N, D) as float32.
Attributes ``embed_dim``, ``patch_size``, ``image_size``, ``num_patches``, ``name``; ``cache_key()`` changes
whenever the features would. A world model holds its encoder frozen and out of its state dict
(:func:`keep_out_of_state_dict`): checkpoints store the encoder's config and ``cache_key`` and rebuild it.

Kinds register a builder ``fn(cfg: dict) -> ObservationEncoder`` with ``@register_encoder("kind")``;
``build_encoder(cfg)`` picks one by ``cfg["kind"]`` (default ``dinov2``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
from typing import Callable

import torch
import torch.nn as nn
import torch.nn.functional as F

ENCODERS: dict[str, Callable[[dict], "ObservationEncoder"]] = {}
#: normalisations of the encoder input: DINO-WM's (0.5, 0.5) and ImageNet's
MEANS = {"dino_wm": (0.5, 0.5, 0.5), "imagenet": (0.485, 0.456, 0.406)}
STDS = {"dino_wm": (0.5, 0.5, 0.5), "imagenet": (0.229, 0.224, 0.225)}
DTYPES = ("float32", "bfloat16")


def register_encoder(kind: str):
    """Decorator: register a builder ``fn(cfg: dict) -> ObservationEncoder`` under ``kind``."""

    def deco(fn):
        ENCODERS[kind] = fn
        return fn

    return deco


def _plain(cfg) -> dict:
    if dataclasses.is_dataclass(cfg):
        return dataclasses.asdict(cfg)
    if hasattr(cfg, "items") and not isinstance(cfg, dict):  # omegaconf DictConfig
        from omegaconf import OmegaConf

        return OmegaConf.to_container(cfg, resolve=True)
    return dict(cfg)


def build_encoder(cfg) -> "ObservationEncoder":
    """Build a frozen encoder from a config (dict, DictConfig or dataclass) whose ``kind`` picks the builder."""
    d = _plain(cfg)
    kind = d.get("kind", "dinov2")
    if kind not in ENCODERS:
        raise ValueError(f"encoder.kind={kind!r} is unknown; registered kinds: {sorted(ENCODERS)}")
    return ENCODERS[kind](d)


def check_dtype(dtype: str) -> str:
    """``dtype`` if it is a compute dtype an encoder supports (``float32``, or ``bfloat16`` autocast)."""
    if dtype not in DTYPES:
        raise ValueError(f"encoder.dtype={dtype!r}, expected 'float32' or 'bfloat16'")
    return dtype


def preprocess(images: torch.Tensor, image_size: int, mean: torch.Tensor | float = 0.5,
               std: torch.Tensor | float = 0.5) -> torch.Tensor:
    """(B, 3, H, W) uint8 or float in [0, 1] -> (B, 3, S, S) float at ``image_size``, ``(x - mean) / std``
    (the default maps [0, 1] to [-1, 1], DINO-WM's transform)."""
    if images.dim() != 4 or images.shape[1] != 3:
        raise ValueError(f"encoder expects (B, 3, H, W) images, got {tuple(images.shape)}")
    x = images.float() / 255.0 if images.dtype == torch.uint8 else images.float()
    if x.shape[-2:] != (image_size, image_size):
        # antialias: downscaling 224 -> 64 px without it aliases the thin walls of the mazes
        x = F.interpolate(x, size=(image_size, image_size), mode="bilinear", antialias=True, align_corners=False)
    return (x - mean) / std


def unfold_patches(x: torch.Tensor, patch_size: int) -> torch.Tensor:
    """(B, 3, S, S) -> its non-overlapping patches in row-major token order (B, N, 3*p*p)."""
    return F.unfold(x, kernel_size=patch_size, stride=patch_size).transpose(1, 2)


def state_dict_digest(state_dict: dict[str, torch.Tensor], algorithm: str = "sha1") -> str:
    """Hex digest of a state dict's names and raw tensor bytes, in name order."""
    h = hashlib.new(algorithm)
    for k in sorted(state_dict):
        h.update(k.encode())
        h.update(state_dict[k].detach().cpu().contiguous().view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def _drop_keys(name: str, mod, state_dict, prefix, local_metadata) -> None:
    for key in [k for k in state_dict if k.startswith(prefix + name + ".")]:
        del state_dict[key]


def _ignore_missing_keys(name: str, mod, incompatible_keys) -> None:
    missing = incompatible_keys.missing_keys
    missing[:] = [k for k in missing if not k.startswith(name + ".") and f".{name}." not in k]


def keep_out_of_state_dict(module: nn.Module, name: str) -> None:
    """Keep the submodule attribute ``name`` of ``module`` (a frozen encoder) out of its state dict: its keys are
    neither saved nor expected when loading (a missing key ``name.*`` or ``*.name.*`` is not an error).

    The hooks are partials of module-level functions, so the module still pickles (a spawned evaluation worker
    receives the model pickled)."""
    module.register_state_dict_post_hook(functools.partial(_drop_keys, name))
    module.register_load_state_dict_post_hook(functools.partial(_ignore_missing_keys, name))


class ObservationEncoder(nn.Module):
    """Base of the encoders: preprocessing (resize + normalise), bf16 autocast option, freezing, cache key.

    Sub-classes set ``name`` and implement ``features`` (normalised images (B, 3, S, S) -> tokens (B, N, D)).
    Once frozen (:meth:`freeze`: no parameter requires grad) an encoder stays in eval mode when a parent module
    calls ``.train()`` and runs without autograd; an encoder that is being trained (``SSLViT`` before it is
    frozen) behaves as any module.
    """

    def __init__(self, image_size: int, patch_size: int, embed_dim: int, normalize: str = "dino_wm",
                 dtype: str = "float32"):
        super().__init__()
        if image_size % patch_size:
            raise ValueError(f"encoder.image_size={image_size} must be a multiple of the patch size {patch_size}")
        if normalize not in MEANS:
            raise ValueError(f"encoder.normalize={normalize!r}, expected one of {sorted(MEANS)}")
        self.image_size, self.patch_size, self.embed_dim = image_size, patch_size, embed_dim
        self.num_patches = (image_size // patch_size) ** 2
        self.normalize, self.dtype = normalize, check_dtype(dtype)
        self.register_buffer("mean", torch.tensor(MEANS[normalize]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(STDS[normalize]).view(1, 3, 1, 1), persistent=False)
        self._weights_hash: str | None = None

    @property
    def frozen(self) -> bool:
        return not any(p.requires_grad for p in self.parameters())

    def freeze(self) -> "ObservationEncoder":
        """The frozen observation model: eval mode, no gradients."""
        for p in self.parameters():
            p.requires_grad_(False)
        return self.eval()

    def train(self, mode: bool = True):
        # a frozen encoder stays in eval mode (dropout / drop-path off) when a parent module calls .train()
        return super().train(mode and not self.frozen)

    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) uint8 or float in [0, 1] -> normalised float (B, 3, S, S)."""
        return preprocess(images, self.image_size, self.mean, self.std)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """images (B, 3, H, W) uint8|float in [0, 1] -> patch tokens (B, N, embed_dim) float32."""
        x = self.preprocess(images)
        ctx = (torch.autocast(x.device.type, dtype=torch.bfloat16) if self.dtype == "bfloat16"
               else contextlib.nullcontext())
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.frozen), ctx:
            z = self.features(x)
        return z.float()

    def key_settings(self) -> list[str]:
        """The settings besides the weights that change the features, as they appear in ``cache_key``."""
        return [f"s{self.image_size}", self.normalize, self.dtype]

    def weights_digest(self) -> str:
        """Hash of the weights (computed once: a frozen encoder's weights do not change)."""
        if self._weights_hash is None:
            self._weights_hash = state_dict_digest(self.state_dict())
        return self._weights_hash

    def cache_key(self) -> str:
        """Changes whenever the features would: name, ``key_settings`` and the weights' hash."""
        return "-".join([self.name, *self.key_settings(), self.weights_digest()[:16]])

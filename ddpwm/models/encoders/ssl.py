"""A ViT patch encoder pretrained self-supervised on task frames: the observation model without the hub.

DDP-WM (like DINO-WM) plans in the patch tokens of a frozen observation model ``g_phi`` (paper Sec. 3.1).
Where DINOv2's weights cannot be fetched, this encoder is trained on the task's own frames and actions
(``python pretrain.py``, :mod:`ddpwm.training.encoder_module`), then frozen and used exactly where DINOv2 is:
``encoder=ssl ckpt=path/to/encoder.pt`` (encoder kind ``ssl``; ``pretrained``, its earlier name, is still accepted:
the checkpoints of the world-model stages trained on it store that name).

It is an :class:`~ddpwm.models.encoders.base.ObservationEncoder` (docs/ARCHITECTURE.md, "Encoder"): the input is
resized to ``image_size`` and normalised with mean = std = 0.5 (DINO-WM's transform), the output is the patch
tokens (B, N, D) after the final LayerNorm. Unlike DINOv2 it is trainable as built; :meth:`freeze` makes it the
frozen observation model.

Checkpoint: a plain dict ``{"format", "version", "config", "state_dict", "meta"}`` written atomically by
:func:`save_encoder_checkpoint` and read with ``ddpwm.utils.io.safe_torch_load`` (``weights_only=True``) by
:func:`load_encoder_checkpoint`, which refuses a checkpoint trained at another image size or patch size (the
patch grid and the position embedding would not match the rest of the pipeline).
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from ddpwm.models.encoders.base import ObservationEncoder, check_dtype, preprocess, register_encoder, state_dict_digest
from ddpwm.utils.io import atomic_path, file_sha256, safe_torch_load

CHECKPOINT_FORMAT = "ddpwm-ssl-encoder"
CHECKPOINT_VERSION = 1
#: what ``encoder.ckpt=`` is, in the messages about a bad file
CHECKPOINT_WHAT = "encoder checkpoint (encoder.ckpt=)"


@dataclass
class SSLEncoderConfig:
    """Shape of the ViT. The default is a CPU-scale ViT (64 px, 8 px patches -> 8 x 8 = 64 tokens of dim 128);
    DINOv2-S's shape is ``image_size=224, patch_size=14, embed_dim=384, depth=12, num_heads=6``."""

    image_size: int = 64
    patch_size: int = 8
    embed_dim: int = 128
    depth: int = 4
    num_heads: int = 4
    mlp_ratio: float = 4.0
    #: "sincos": fixed 2D sine-cosine position embedding (MAE); "learned": a learned one (ViT, DINOv2)
    pos_embed: str = "sincos"
    seed: int = 0

    def __post_init__(self) -> None:
        if self.image_size % self.patch_size != 0:
            raise ValueError(
                f"SSLEncoderConfig: image_size {self.image_size} must be a multiple of patch_size {self.patch_size}"
            )
        if self.pos_embed not in ("sincos", "learned"):
            raise ValueError(f"SSLEncoderConfig: pos_embed must be 'sincos' or 'learned', got {self.pos_embed!r}")
        if self.pos_embed == "sincos" and self.embed_dim % 4:
            raise ValueError(
                f"SSLEncoderConfig: a sincos position embedding needs embed_dim % 4 == 0, got {self.embed_dim}"
            )
        if self.embed_dim % self.num_heads != 0:
            raise ValueError(
                f"SSLEncoderConfig: embed_dim {self.embed_dim} must be a multiple of num_heads {self.num_heads}"
            )

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "config") -> "SSLEncoderConfig":
        """Build from a dict, naming the unknown keys of ``source`` if there are any."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"{source}: unknown encoder config keys {unknown}; expected a subset of {sorted(known)}")
        return cls(**d)


def changed_patches(prev: torch.Tensor, nxt: torch.Tensor, image_size: int, patch_size: int, threshold: float):
    """Patches whose pixels changed between two frames: (B, 3, H, W) x 2 -> (B, N) bool.

    A patch changed when any pixel of it (at the encoder's input size, values in [0, 1]) moved by more than
    ``threshold`` in any channel."""
    a = preprocess(prev, image_size) * 0.5 + 0.5  # (B, 3, S, S) in [0, 1]
    b = preprocess(nxt, image_size) * 0.5 + 0.5
    diff = (a - b).abs().amax(1, keepdim=True)  # (B, 1, S, S)
    return F.max_pool2d(diff, patch_size).flatten(1) > threshold  # (B, N)


def sincos_2d(grid: int, dim: int) -> torch.Tensor:
    """Fixed 2D sine-cosine position embedding (MAE's): (grid*grid, dim), half the channels for the row and half
    for the column, each half sin/cos of the index at dim/4 geometric frequencies."""
    omega = 1.0 / 10000 ** (torch.arange(dim // 4, dtype=torch.float64) / (dim // 4))  # (dim/4,)
    pos = torch.arange(grid, dtype=torch.float64)
    ang = pos[:, None] * omega[None]  # (grid, dim/4)
    axis = torch.cat([ang.sin(), ang.cos()], dim=1)  # (grid, dim/2)
    rows = axis[:, None, :].expand(grid, grid, -1)
    cols = axis[None, :, :].expand(grid, grid, -1)
    return torch.cat([rows, cols], dim=-1).reshape(grid * grid, dim).float()  # (N, dim)


class SSLViT(ObservationEncoder):
    """Pre-LN ViT over non-overlapping patches, no class token: images -> patch tokens (B, N, D).

    Trainable as built; :meth:`freeze` turns it into the frozen observation model (eval, no grad). ``dtype``:
    "float32", or "bfloat16" for bf16 autocast of the forward pass (weights stay float32)."""

    def __init__(self, cfg: SSLEncoderConfig | None = None, dtype: str = "float32") -> None:
        cfg = cfg or SSLEncoderConfig()
        super().__init__(cfg.image_size, cfg.patch_size, cfg.embed_dim, "dino_wm", dtype)
        self.cfg = cfg
        self.grid = cfg.image_size // cfg.patch_size
        self.name = f"ssl-vit-{cfg.image_size}px-p{cfg.patch_size}-d{cfg.embed_dim}x{cfg.depth}"
        #: sha256 of the checkpoint file it was loaded from (else the weights are hashed at each cache_key())
        self._content_hash: str | None = None

        gen = torch.Generator().manual_seed(cfg.seed)
        self.patch_embed = nn.Conv2d(3, cfg.embed_dim, kernel_size=cfg.patch_size, stride=cfg.patch_size)
        if cfg.pos_embed == "sincos":
            # fixed and smooth in the patch position: the agent's position is readable from the first step on,
            # which is what the objectives need to learn a coordinate of it (measured: docs/encoder.md)
            self.register_buffer("pos_embed", sincos_2d(self.grid, cfg.embed_dim)[None], persistent=False)
        else:
            self.pos_embed = nn.Parameter(torch.zeros(1, self.num_patches, cfg.embed_dim))
        # torch's pre-LN encoder layer is the standard ViT block (MHSA + GELU MLP, residuals)
        layer = nn.TransformerEncoderLayer(
            cfg.embed_dim,
            cfg.num_heads,
            dim_feedforward=int(cfg.embed_dim * cfg.mlp_ratio),
            dropout=0.0,
            activation="gelu",
            batch_first=True,
            norm_first=True,
        )
        self.blocks = nn.TransformerEncoder(layer, cfg.depth, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(cfg.embed_dim)
        self._init_weights(gen)

    def _init_weights(self, gen: torch.Generator) -> None:
        for name, p in self.named_parameters():
            if name == "patch_embed.weight":
                # as a linear layer (MAE): with 0.02 the few pixels of a small agent barely register next to
                # the position embedding, and the objectives learn much more slowly
                w = p.data.view(p.shape[0], -1)
                nn.init.xavier_uniform_(w, generator=gen)
            elif p.ndim >= 2:
                nn.init.trunc_normal_(p, std=0.02, a=-0.04, b=0.04, generator=gen)
            elif "norm" in name and name.endswith("weight"):
                nn.init.ones_(p)
            else:
                nn.init.zeros_(p)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        x = self.patch_embed(x).flatten(2).transpose(1, 2)  # (B, N, D)
        x = self.blocks(x + self.pos_embed)  # (B, N, D)
        return self.norm(x)  # (B, N, D)

    def key_settings(self) -> list[str]:
        return [self.dtype]  # image size, patch size and width are in the name; the normalisation is fixed

    def weights_digest(self) -> str:
        """The checkpoint file's sha256 when loaded from one, else a hash of the current weights (which change
        while the encoder trains)."""
        return self._content_hash or state_dict_digest(self.state_dict(), "sha256")


def save_encoder_checkpoint(model: SSLViT, path: str | os.PathLike, meta: dict[str, Any] | None = None) -> Path:
    """Write ``model``'s config and weights to ``path`` atomically (``ddpwm.utils.io``); returns the path.

    ``meta`` (plain types only: str, int, float, bool, lists/dicts of them) records provenance, e.g. the
    objective, dataset and training steps."""
    path = Path(path)
    payload = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "config": asdict(model.cfg),
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        "meta": dict(meta or {}),
    }
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)
    return path


def load_encoder_checkpoint(
    path: str | os.PathLike, image_size: int | None = None, patch_size: int | None = None
) -> tuple[SSLViT, dict[str, Any]]:
    """Load a frozen :class:`SSLViT` and its ``meta`` from ``path`` (``ddpwm.utils.io.safe_torch_load``).

    A missing file raises ``FileNotFoundError``; a file that is not plain tensors (a pickle that would run
    code, which is never executed), truncated or of another format raises ``UnsafeOrBadFile``; both name the
    path and ``encoder.ckpt=``. ``image_size`` / ``patch_size``, when given, must equal the checkpoint's: a
    checkpoint trained at another size is refused with a ``ValueError`` naming both values (its position
    embedding and patch grid are fixed)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"{CHECKPOINT_WHAT} {path} does not exist: train one with `python pretrain.py` and pass "
            "it as encoder.ckpt=<run dir>/encoder.pt (encoder kind ssl)"
        )
    payload = safe_torch_load(path, what=CHECKPOINT_WHAT)
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        got = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise ValueError(
            f"{path} is not a ddpwm self-supervised encoder checkpoint (format {got!r}, expected "
            f"{CHECKPOINT_FORMAT!r}); the encoder stage writes one as encoder.pt next to its Lightning checkpoints"
        )
    if payload.get("version") != CHECKPOINT_VERSION:
        raise ValueError(f"{path}: encoder checkpoint version {payload.get('version')}, expected {CHECKPOINT_VERSION}")
    cfg = SSLEncoderConfig.from_dict(payload["config"], source=str(path))
    for key, want in (("image_size", image_size), ("patch_size", patch_size)):
        have = getattr(cfg, key)
        if want is not None and int(want) != have:
            raise ValueError(
                f"encoder checkpoint {path} was trained with {key}={have} (image_size={cfg.image_size}, "
                f"patch_size={cfg.patch_size}) but the config asks for {key}={want}; set encoder.{key}={have} "
                "or pretrain an encoder at that size"
            )
    model = SSLViT(cfg)
    model.load_state_dict(payload["state_dict"])
    model._content_hash = file_sha256(path)
    return model.freeze(), dict(payload.get("meta", {}))


@register_encoder("ssl")
@register_encoder("pretrained")  # the kind's earlier name, stored in the checkpoints trained on it
def build_ssl_encoder(cfg: Any) -> SSLViT:
    """Builder of encoder kind ``ssl`` (and ``pretrained``): ``cfg`` has ``ckpt`` and optional ``image_size``,
    ``patch_size`` (refused when they differ from the checkpoint's) and ``dtype`` (float32, or bfloat16 autocast)."""
    get = cfg.get if hasattr(cfg, "get") else lambda k, d=None: getattr(cfg, k, d)
    ckpt = get("ckpt")
    if not ckpt:
        raise ValueError(
            "the self-supervised encoder (encoder kind ssl) needs a checkpoint: pass ckpt=<path to encoder.pt> "
            "(written by `python pretrain.py`)"
        )
    model, _ = load_encoder_checkpoint(ckpt, image_size=get("image_size"), patch_size=get("patch_size"))
    model.dtype = check_dtype(get("dtype", "float32") or "float32")
    return model

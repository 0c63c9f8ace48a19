"""The inference precision of a world model: bf16 weights and activations where the hardware has bf16 matmul units.

``resolve_dtype("auto", device)`` is bf16 on CUDA devices that support it and on CPUs with AMX-BF16 or
AVX512-BF16 (oneDNN runs bf16 matmuls there several times faster than fp32), fp32 elsewhere; ``"fp32"`` and
``"bf16"`` force one. ``inference_copy(model, dtype)`` gives the model to run: the model itself in fp32, else a
copy with every parameter and buffer cast once (no per-op casts as under autocast), sharing the attached
frozen encoder, which keeps its own dtype. Its inputs are cast on entry (``WorldModel.encode_tokens``,
``predict``, ``rollout``), its outputs are in its dtype: callers that need fp32 (the goal cost) cast them.

``token_error`` is the accuracy guard of the fast path: the error of a model's predictions against the same
model in fp32 on fixed inputs (docs/benchmarks.md has the measured figures, ``python -m ddpwm.bench.accuracy``).
"""

from __future__ import annotations

import copy
from pathlib import Path

import torch
import torch.nn as nn

#: the settings of ``eval.dtype``
DTYPES = ("auto", "fp32", "bf16")

_TORCH = {"fp32": torch.float32, "bf16": torch.bfloat16}


def cpu_has_fast_bf16() -> bool:
    """True when this CPU has bf16 matmul instructions (AMX-BF16 or AVX512-BF16)."""
    cpu = getattr(torch, "cpu", None)
    for probe in ("_is_amx_tile_supported", "_is_avx512_bf16_supported"):
        fn = getattr(cpu, probe, None)
        if fn is not None:
            try:
                if fn():
                    return True
            except RuntimeError:
                pass
    try:  # torch builds without the probes: the kernel's flags
        flags = Path("/proc/cpuinfo").read_text().split()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def resolve_dtype(setting: str, device: torch.device | str = "cpu") -> torch.dtype:
    """``eval.dtype`` (auto | fp32 | bf16) -> the torch dtype a model runs in on ``device``."""
    if setting not in DTYPES:
        raise ValueError(f"dtype must be one of {DTYPES}, got {setting!r}")
    if setting != "auto":
        return _TORCH[setting]
    device = torch.device(device)
    if device.type == "cuda":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float32
    if device.type == "cpu":
        return torch.bfloat16 if cpu_has_fast_bf16() else torch.float32
    return torch.float32


def training_precision(setting: str = "auto", device: torch.device | str = "cpu") -> str:
    """A Lightning ``trainer.precision`` for ``setting``: ``"auto"`` is bf16 autocast (``"bf16-mixed"``) where
    ``resolve_dtype("auto", device)`` is bf16, ``"32-true"`` elsewhere; anything else is returned as given. On a CPU
    without bf16 units, bf16 is emulated and several times slower than fp32."""
    if setting != "auto":
        return setting
    return "bf16-mixed" if resolve_dtype("auto", device) == torch.bfloat16 else "32-true"


def dtype_name(dtype: torch.dtype) -> str:
    return {v: k for k, v in _TORCH.items()}.get(dtype, str(dtype).replace("torch.", ""))


def model_dtype(model: nn.Module) -> torch.dtype:
    """The dtype of a model's first floating-point parameter (fp32 for a model without any)."""
    return next((p.dtype for p in model.parameters() if p.is_floating_point()), torch.float32)


def inference_copy(model: nn.Module, dtype: torch.dtype) -> nn.Module:
    """The model to run in ``dtype``: ``model`` itself when it already is, else a cast copy (the training model is
    left untouched) sharing ``model.encoder`` (not copied, not cast). Anything that is not an ``nn.Module`` with
    floating-point parameters (e.g. the simulator stand-in of ``ddpwm.analysis.oracle_plan``) is returned as is."""
    if not isinstance(model, nn.Module) or not any(p.is_floating_point() for p in model.parameters()):
        return model
    if model_dtype(model) == dtype:
        return model
    encoder = getattr(model, "encoder", None)
    if encoder is not None:
        model.encoder = None
    try:
        fast = copy.deepcopy(model).to(dtype)
    finally:
        if encoder is not None:
            model.encoder = encoder
    fast = fast.eval().requires_grad_(False)
    if can_pack(fast):
        pack_linears(fast)
    if encoder is not None:
        fast.encoder = encoder
    return fast


class PackedLinear(nn.Module):
    """Inference-only ``nn.Linear`` on oneDNN's CPU kernel with the weight pre-packed once (bf16: AMX tiles), its
    bias and optionally the GELU fused into the matmul. ``weight`` / ``bias`` stay for code that reads them."""

    def __init__(self, linear: nn.Linear, act: str = "none"):
        super().__init__()
        self.in_features, self.out_features, self.act = linear.in_features, linear.out_features, act
        self.weight, self.bias = linear.weight, linear.bias
        self.register_buffer("packed", torch.ops.mkldnn._reorder_linear_weight(linear.weight.detach(), None),
                             persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = torch.ops.mkldnn._linear_pointwise(x.reshape(-1, self.in_features), self.packed, self.bias, self.act, [],
                                               "none" if self.act == "gelu" else "")
        return y.view(*x.shape[:-1], self.out_features)


def can_pack(model: nn.Module) -> bool:
    """oneDNN's packed bf16 linears apply: a bf16 model on a CPU with bf16 matmul instructions."""
    p = next(model.parameters(), None)
    return (p is not None and p.dtype == torch.bfloat16 and p.device.type == "cpu"
            and torch.backends.mkldnn.is_available() and cpu_has_fast_bf16())


def pack_linears(model: nn.Module, min_features: int = 64) -> nn.Module:
    """Replace (in place) every ``nn.Linear`` of a bf16 CPU model whose in and out widths are >= ``min_features`` by
    a ``PackedLinear``; an MLP's first layer takes its GELU in. Measured on this project's 2-core Xeon (AMX): the
    localizer's 212 -> 768 + GELU 5x faster than ``F.linear`` + ``F.gelu`` in bf16 (docs/benchmarks.md)."""
    from ddpwm.models.blocks import MLP

    for module in list(model.modules()):
        if isinstance(module, MLP) and isinstance(module.fc1, nn.Linear) and not module.fc1_has_gelu:
            module.fc1, module.fc1_has_gelu = PackedLinear(module.fc1, "gelu"), True
        for name, child in list(module.named_children()):
            if isinstance(child, nn.Linear) and min(child.in_features, child.out_features) >= min_features:
                setattr(module, name, PackedLinear(child))
    return model


@torch.no_grad()
def token_error(reference: nn.Module, fast: nn.Module, z: dict, actions: torch.Tensor,
                hist_actions: torch.Tensor | None = None) -> dict[str, float]:
    """Error of ``fast``'s rollout against ``reference``'s (the same model in fp32) from z (B, h, ...) with actions
    (B, H, Da): per predicted step, the max and mean absolute error of the visual tokens and their error relative
    to the reference tokens' RMS (``rel_rms``: ||fast - ref|| / ||ref||). Inputs are fp32; ``fast`` casts them."""
    ref = reference.rollout(z, actions, hist_actions)
    out = fast.rollout(z, actions, hist_actions)
    d = out["visual"].float() - ref["visual"]  # (B, H, N, Dv)
    rel = d.pow(2).mean(dim=(0, 2, 3)).sqrt() / ref["visual"].pow(2).mean(dim=(0, 2, 3)).sqrt()  # (H,)
    return {
        "max_abs": [float(v) for v in d.abs().amax(dim=(0, 2, 3))],
        "mean_abs": [float(v) for v in d.abs().mean(dim=(0, 2, 3))],
        "rel_rms": [float(v) for v in rel],
        "proprio_max_abs": [float(v) for v in (out["proprio"].float() - ref["proprio"]).abs().amax(dim=(0, 2))],
    }

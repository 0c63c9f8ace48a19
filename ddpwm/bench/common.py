"""What the benchmarks share: paper-scale models, synthetic inputs, and a fixed number of changed patches.

The cost of a DDP-WM step depends on k = max(k_min, max changed count over the batch) (Appendix E), i.e. on
what the localizer flags. ``changed_patches`` pins that count: a forward hook replaces the localizer's logits
(after the localizer ran, so its cost is still paid) by logits that flag exactly ``n`` random patches of every
sample. Everything downstream -- the mask rule, the adaptive sparse size, the primary predictor, the LRM --
runs unchanged.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import os
import platform
import shlex
import sys
import subprocess
from typing import Any, Callable, Iterator, Mapping

import torch

from ddpwm.models import DDPWM, WorldModel, build_world_model, paper_config
from ddpwm.models.precision import cpu_has_fast_bf16
from ddpwm.utils.memory import keep_host_memory

#: the model kinds compared by the benchmarks (naive sparse costs DDP-WM minus the LRM)
BENCH_KINDS = ("ddpwm", "dense")


def paper_models(task: str, kinds=BENCH_KINDS, seed: int = 0) -> dict[str, WorldModel]:
    """Paper-scale, randomly initialised models of ``task`` in eval mode, gradients off."""
    torch.manual_seed(seed)
    return {kind: build_world_model(kind, paper_config(kind, task)).eval().requires_grad_(False) for kind in kinds}


def step_inputs(wm: WorldModel, batch: int, generator: torch.Generator, dtype=torch.float32):
    """Random inputs of one prediction step from a full history window: z (B, h, ...) and actions (B, h, Da)."""
    cfg = wm.cfg
    h = cfg.num_hist
    visual = torch.randn(batch, h, cfg.num_patches, cfg.visual_dim, generator=generator, dtype=dtype)
    proprio = torch.randn(batch, h, cfg.proprio_dim, generator=generator, dtype=dtype)
    action = torch.randn(batch, h, cfg.action_dim, generator=generator, dtype=dtype)
    with torch.no_grad():
        z = wm.encode_tokens(visual, proprio)
    return z, action


@contextlib.contextmanager
def changed_patches(wm: WorldModel, n: int | None, seed: int = 0) -> Iterator[None]:
    """Within the block, DDP-WM's localizer flags exactly ``n`` random patches per sample (``None``: untouched).

    A dense model is left alone (it has no localizer).
    """
    if n is None or not isinstance(wm, DDPWM):
        yield
        return
    N = wm.cfg.num_patches
    if not 0 <= n <= N:
        raise ValueError(f"changed patch count must be in [0, {N}], got {n}")
    gen = torch.Generator().manual_seed(seed)

    def hook(module, args, logits):  # logits (B, N, 4)
        B = logits.shape[0]
        order = torch.rand(B, N, generator=gen).argsort(dim=1)[:, :n]  # (B, n) patches to flag
        flagged = torch.zeros(B, N, dtype=torch.bool).scatter_(1, order, True).to(logits.device)
        out = torch.full_like(logits, -20.0)
        out[..., 0] = torch.where(flagged, torch.full_like(out[..., 0], 20.0), out[..., 0])
        return out

    handle = wm.localizer.register_forward_hook(hook)
    try:
        yield
    finally:
        handle.remove()


def machine() -> dict[str, str | int]:
    """The CPU model name (``lscpu``), core count and library versions, for the benchmark record."""
    name = platform.processor() or "unknown"
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        for line in out.splitlines():
            if line.startswith("Model name:"):
                name = line.split(":", 1)[1].strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return {
        "cpu": name,
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),  # the widest vector ISA torch dispatches to
        "fast_bf16": cpu_has_fast_bf16(),
        "cores": os.cpu_count() or 0,
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else "none",
    }


def now() -> str:
    """UTC time to the minute, as the benchmark records write it."""
    return dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")


def run_record(prog: str, argv: list[str] | None) -> dict:
    """The header of a benchmark's JSON record: the command line, machine, start time and load average (1 min);
    ``finish_record`` adds the end time and load. Every model of the process runs with freed host memory kept for
    reuse, as the planner does (``ddpwm.utils.memory.keep_host_memory``, process-wide: the official code too)."""
    args = sys.argv[1:] if argv is None else argv
    return {"command": " ".join([prog, *map(shlex.quote, args)]), "machine": machine(), "started": now(),
            "load_average_start": os.getloadavg()[0], "keep_host_memory": keep_host_memory()}


def finish_record(record: dict) -> dict:
    record.update(finished=now(), load_average_end=os.getloadavg()[0])
    return record


def checkpoint_models(specs: list[str], error: Callable[[str], None]) -> tuple[Callable[[str], dict], str]:
    """``["dense=CKPT", "ddpwm=CKPT"]`` -> (models_for, task): the trained models of one experiment (``--model`` of
    the throughput and decision-time benchmarks); ``dense=same-scale``: a randomly initialised dense model of the
    DDP-WM checkpoint's scale instead; ``error`` reports a bad spec
    (``argparse``'s ``parser.error``)."""
    from ddpwm.checkpoints import load_world_model

    models, envs = {}, set()
    for spec in specs:
        kind, sep, path = spec.partition("=")
        if not sep or kind not in ("dense", "ddpwm"):
            error(f"--model {spec!r}: expected dense=CKPT or ddpwm=CKPT")
        if kind == "dense" and path == SAME_SCALE:
            continue  # built below from the DDP-WM checkpoint
        wm, meta = load_world_model(path, attach_encoder=False)
        if meta["kind"] != kind:
            error(f"--model {spec!r}: {path} holds a {meta['kind']!r} model (stage {meta['stage']!r}), not {kind!r}")
        models[kind] = wm
        envs.add(meta["data"]["env_id"])
    if f"dense={SAME_SCALE}" in specs and "ddpwm" in models:
        models["dense"] = same_scale_dense(models["ddpwm"], cpu_dense_layers())
    if set(models) != {"dense", "ddpwm"}:
        error(f"--model needs both dense=CKPT (or dense={SAME_SCALE}) and ddpwm=CKPT, got {sorted(models)}")
    if len(envs) != 1:
        error(f"--model checkpoints come from different envs: {sorted(envs)}")
    env = envs.pop().lower()
    task = next((t for t in ("pusht", "pointmaze", "wall", "rope", "granular") if t in env), env)
    return (lambda _task: models), task


#: the refusal of ``--history`` without ``--model`` (benchmarks rebuilding checkpoints' models with ``at_history``)
HISTORY_NEEDS_MODEL = "--history rebuilds the --model checkpoints' models at another history: it needs --model"


def at_history(models: dict[str, torch.nn.Module], num_hist: int, seed: int = 0) -> dict[str, torch.nn.Module]:
    """The models rebuilt with ``num_hist`` frames of history and otherwise their sizes, randomly initialised: what
    a model of a checkpoint's scale costs at another history (its weights do not change its decision time; DDP-WM's
    localizer is pinned by ``--changed``)."""
    import dataclasses

    torch.manual_seed(seed)
    return {kind: build_world_model(kind, dataclasses.replace(wm.cfg, num_hist=num_hist)).eval().requires_grad_(False)
            for kind, wm in models.items()}


#: ``--model dense=same-scale``: time a dense model of the DDP-WM checkpoint's scale (randomly initialised)
SAME_SCALE = "same-scale"


def cpu_dense_layers() -> dict:
    """The CPU scale's dense transformer layers (``model.dense`` of ddpwm/conf/experiment/cpu.yaml)."""
    from omegaconf import OmegaConf

    from ddpwm.conf import config_dir

    return OmegaConf.to_container(OmegaConf.load(config_dir() / "experiment" / "cpu.yaml").model.dense)


def same_scale_dense(wm, layers: Mapping[str, Any], seed: int = 0) -> torch.nn.Module:
    """A randomly initialised dense (DINO-WM) model with ``wm``'s token sizes (patches, widths, history) and the
    transformer ``layers`` (``model.dense`` of the experiment: depth, heads, head_dim, mlp_dim): the dense model
    of the same scale, for timing only -- decision time does not depend on its weights."""
    import dataclasses

    from ddpwm.models.dense import DenseConfig
    from ddpwm.models.world_model import WorldModelConfig

    sizes = {f.name: getattr(wm.cfg, f.name) for f in dataclasses.fields(WorldModelConfig)}
    torch.manual_seed(seed)
    cfg = DenseConfig(**sizes, **{k: v for k, v in layers.items() if k != "kind"})
    return build_world_model("dense", cfg).eval().requires_grad_(False)

"""FLOPs of one world-model step per sample (paper Table 2), DDP-WM per part beside the dense baseline.

    python -m ddpwm.bench.flops                      # Push-T (3 x 196 tokens) and Wall (1 x 196), k = k_min
    python -m ddpwm.bench.flops --tasks pusht --changed 32 64 --json flops.json
    python -m ddpwm.bench.flops --model ddpwm=CKPT --model dense=CKPT --changed 17 [--history 3]   # trained models

Counted with ``torch.utils.flop_counter.FlopCounterMode`` (2 FLOPs per multiply-add) on one sample, inside the
MATH scaled-dot-product-attention backend: on CPU the fused attention kernels have no FLOP formula and would
count 0, the MATH backend decomposes attention into the matmuls that are counted. Two figures per part:

* ``all``: every op FlopCounterMode counts -- linear layers and the attention matmuls (QK^T, AV). Elementwise
  ops (LayerNorm, GELU, softmax, gather/scatter) have no formula and count 0, as in the reference release's
  per-part numbers.
* ``linear``: only the FLOPs inside ``nn.Linear`` modules. This is how the paper's DINO-WM figures (23 G
  Push-T, 7.8 G Wall) were counted: the DINO-WM release counts 23.4 G / 7.8 G with linear layers only.

A DDP-WM step is counted as a whole (``wm.predict``) and attributed to its parts by module hooks (embeddings,
fusion, localizer, primary, LRM); ``other`` is whatever fell outside them and should be 0. The number of
changed patches is pinned with ``ddpwm.bench.common.changed_patches`` (default: k_min of them, so k = k_min).
"""

from __future__ import annotations

import argparse
import json
from contextlib import ExitStack
from typing import Callable, Iterable

import torch
import torch.nn as nn
from torch.nn.attention import SDPBackend, sdpa_kernel
from torch.utils.flop_counter import FlopCounterMode

from ddpwm.bench.common import (HISTORY_NEEDS_MODEL, at_history, changed_patches, checkpoint_models, finish_record,
                                paper_models, run_record, step_inputs)
from ddpwm.models import DDPWM, WorldModel
from ddpwm.utils.io import write_text_atomic

#: the DDP-WM parts of Table 2 and the modules they consist of
DDPWM_PARTS = {
    "embed": ("proprio_encoder", "action_encoder"),
    "fusion": ("fusion",),
    "localizer": ("localizer",),
    "primary": ("primary",),
    "lrm": ("lrm",),
}
DENSE_PARTS = {"embed": ("proprio_encoder", "action_encoder"), "predictor": ("vit",)}

#: the published figures (G) and how they were counted, printed beside ours
PAPER = {
    "pusht": {"dense": 23.0, "ddpwm": 2.5},
    "wall": {"dense": 7.8, "ddpwm": 2.5},
}
REFERENCE_PARTS_K32_H3 = {"fusion": 0.51, "localizer": 1.39, "primary": 1.30, "lrm": 0.14}  # all ops, G
PAPER_NOTE = (
    "paper Table 2: DINO-WM 23 G (Push-T) / 7.8 G (Wall) = linear layers only, 2 x MAC (the DINO-WM release "
    "counts 23.4 G / 7.8 G that way); DDP-WM 2.5 G on both tasks, counting not stated. The DDP-WM release's "
    "per-part figures at k=32, h=3, all ops: fusion 0.51, localizer 1.39, primary 1.30, LRM 0.14 G."
)


class _PartCounter:
    """Forward hooks attributing the counter's running total to parts and to ``nn.Linear`` modules."""

    def __init__(self, counter: FlopCounterMode, model: nn.Module, parts: dict[str, tuple[str, ...]]):
        self.counter = counter
        self.all = {p: 0 for p in parts}
        self.linear = {p: 0 for p in parts}
        self._handles = []
        for part, names in parts.items():
            for name in names:
                mod = getattr(model, name, None)
                if mod is None:
                    continue
                self._hook(mod, self.all, part)
                for sub in mod.modules():
                    if isinstance(sub, nn.Linear):
                        self._hook(sub, self.linear, part)

    def _hook(self, mod: nn.Module, table: dict[str, int], part: str) -> None:
        start: list[int] = []

        def pre(module, args):
            start.append(self.counter.get_total_flops())

        def post(module, args, out):
            table[part] += self.counter.get_total_flops() - start.pop()

        self._handles += [mod.register_forward_pre_hook(pre), mod.register_forward_hook(post)]

    def remove(self) -> None:
        for h in self._handles:
            h.remove()


def count_step(wm: WorldModel, changed: int | None = None, seed: int = 0) -> dict:
    """FLOPs of one prediction step (``wm.predict`` from a full history window; the dense model's full forward over
    the window) for one sample.

    Returns ``{"total": all-ops FLOPs, "linear_total": linear-only FLOPs, "parts": {part: FLOPs},
    "linear_parts": {...}, "other": FLOPs outside the parts, "k": primary length (DDP-WM)}``.
    """
    parts = DDPWM_PARTS if isinstance(wm, DDPWM) else DENSE_PARTS
    z, action = step_inputs(wm, 1, torch.Generator().manual_seed(seed))
    counter = FlopCounterMode(display=False)
    k_seen: list[int] = []
    with ExitStack() as stack:
        stack.enter_context(torch.no_grad())
        stack.enter_context(sdpa_kernel(SDPBackend.MATH))
        stack.enter_context(changed_patches(wm, changed, seed))
        tracker = _PartCounter(counter, wm, parts)
        if isinstance(wm, DDPWM):
            h = wm.primary.register_forward_hook(lambda m, a, out: k_seen.append(out.shape[1]))
            stack.callback(h.remove)
        stack.callback(tracker.remove)
        with counter:
            if isinstance(wm, DDPWM):
                wm.predict(z, action)
            else:  # the full forward over the window, as DINO-WM counts it (predict skips the last block's
                wm(wm.tokens(z, action))  # outputs at the earlier frames, which only the last frame's prediction needs)
    total = counter.get_total_flops()
    out = {
        "total": total,
        "linear_total": sum(tracker.linear.values()),
        "parts": tracker.all,
        "linear_parts": tracker.linear,
        "other": total - sum(tracker.all.values()),
    }
    if k_seen:
        out["k"] = k_seen[0]
    return out


def run(tasks: Iterable[str] = ("pusht", "wall"), changed: Iterable[int | None] = (None,),
        models_for: Callable[[str], dict[str, WorldModel]] = paper_models) -> dict:
    """FLOPs of DDP-WM and dense on each task (``models_for(task)``: the paper-scale models by default);
    ``changed`` patch counts for DDP-WM (None = k_min)."""
    results = {}
    for task in tasks:
        models = models_for(task)
        ddpwm, dense = models["ddpwm"], models["dense"]
        k_min = ddpwm.cfg.primary.k_min
        entry = {"num_hist": ddpwm.cfg.num_hist, "num_patches": ddpwm.cfg.num_patches, "k_min": k_min,
                 "paper_scale": models_for is paper_models,
                 "dense": count_step(dense), "ddpwm": {}}
        for n in changed:
            n_eff = k_min if n is None else n
            r = count_step(ddpwm, n_eff)
            r["reduction_all"] = entry["dense"]["total"] / r["total"]
            r["reduction_linear"] = entry["dense"]["linear_total"] / r["linear_total"]
            entry["ddpwm"][str(n_eff)] = r
        results[task] = entry
    return results


def format_table(results: dict) -> str:
    """A Markdown table of the figures in G, ours beside the paper's."""
    g = lambda x: f"{x / 1e9:.2f}"
    def paper(task: str, kind: str) -> str:
        # the paper's figure, for the paper-scale models (records without the field were all of those)
        paper_scale = results[task].get("paper_scale", True)
        return f"{PAPER[task][kind]} G" if paper_scale and task in PAPER else "-"

    lines = [
        "| task | model | changed (k) | embed | fusion | localizer | primary | LRM | total all ops | total linear only | paper | reduction all / linear |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for task, e in results.items():
        d = e["dense"]
        lines.append(f"| {task} ({e['num_hist']}x{e['num_patches']}) | dense | - | {g(d['parts']['embed'])} | | | "
                     f"{g(d['parts']['predictor'])} (ViT) | | {g(d['total'])} | {g(d['linear_total'])} | "
                     f"{paper(task, 'dense')} | 1 |")
        for n, r in e["ddpwm"].items():
            p = r["parts"]
            lines.append(
                f"| {task} | DDP-WM | {n} ({r.get('k')}) | {g(p['embed'])} | {g(p['fusion'])} | {g(p['localizer'])} | "
                f"{g(p['primary'])} | {g(p['lrm'])} | {g(r['total'])} | {g(r['linear_total'])} | "
                f"{paper(task, 'ddpwm')} | {r['reduction_all']:.2f}x / {r['reduction_linear']:.2f}x |"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m ddpwm.bench.flops", description=__doc__.split("\n\n")[0])
    ap.add_argument("--tasks", nargs="+", default=["pusht", "wall"])
    ap.add_argument("--changed", nargs="+", type=int, default=None,
                    help="changed patches per sample for DDP-WM (default: k_min, so k = k_min)")
    ap.add_argument("--json", default=None, help="also write the raw figures here (atomically)")
    ap.add_argument("--model", action="append", default=[], metavar="KIND=CKPT",
                    help="count trained checkpoints instead (dense=CKPT or dense=same-scale, and ddpwm=CKPT)")
    ap.add_argument("--history", type=int, default=None, help="with --model: the models' sizes at this history")
    args = ap.parse_args(argv)
    if args.history is not None and not args.model:
        ap.error(HISTORY_NEEDS_MODEL)
    record = run_record("python -m ddpwm.bench.flops", argv)
    models_for = paper_models
    if args.model:
        trained_for, task = checkpoint_models(args.model, ap.error)
        models = trained_for(task)
        models = models if args.history is None else at_history(models, args.history)
        models_for, args.tasks = (lambda _task: models), [task]
    results = run(args.tasks, args.changed or (None,), models_for)
    print(format_table(results))
    print()
    print(PAPER_NOTE)
    if args.json:
        write_text_atomic(args.json, json.dumps({**finish_record(record), "results": results}, indent=1) + "\n")
    return results


if __name__ == "__main__":
    main()

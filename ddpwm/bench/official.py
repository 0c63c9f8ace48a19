"""ddpwm against the official code, side by side in one process: DDP-WM vs the release's ``DDP_Predictor``, and
the dense model vs DINO-WM's ``ViTPredictor``.

    python -m ddpwm.bench.official --ddp-wm /tmp/ref/HCPLab-SYSU+DDP-WM --dino-wm /tmp/ref/gaoyuezhou+dino_wm \\
        --batches 32 300 --dtypes fp32 bf16 --reps 7 --json docs/results/bench/official_pusht.json

``--ddp-wm`` / ``--dino-wm`` are checkouts (or ``git archive`` exports) of github.com/HCPLab-SYSU/DDP-WM and
github.com/gaoyuezhou/dino_wm; their predictor classes are imported from there at run time, each release's
``models`` package under its own name so both live in one process. Nothing of theirs is in this repository. They
import ``einops`` (and the DDP-WM release ``scipy``): put a folder holding it on ``PYTHONPATH`` if the venv lacks it
(``pip install --no-deps --target /tmp/ref/pydeps einops``).

One step from a full history window at the paper's Push-T config (3 x 196 tokens of 404, the releases' sizes,
random weights): theirs ``DDP_Predictor(z_history)`` (stage ``inference``) and ``ViTPredictor(x)`` on the
(B, 3 x 196, 404) tokens, ours ``wm.predict(z, action)`` (which also embeds and tiles the action). DDP-WM runs at
k = 32 on both sides: our localizer is pinned to 32 changed patches (``changed_patches``), theirs to none, which
its ``force_fixed_k_mask`` pads to 32. ``fp32``: everything fp32; ``bf16``: every model and its inputs cast to
bf16 once (ours: the planner's fast path, ``ddpwm.models.precision``). The models alternate (order flipped every
repetition) after an untimed warm-up call at the timed batch; the figure is the median of ``--reps`` calls.

Adjustments to their code made at run time, none of which changes what it computes: their ViT ``Attention`` puts
its mask on ``'cuda'`` when built (redirected to the device the benchmark runs on while the models are built);
their LRM returns a transposed (non-contiguous) tensor that their final ``.view`` cannot take at batch > 1
(docs/REFERENCE.md), so its output is made contiguous (one copy of the background tokens, charged to theirs).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import os
import statistics
import sys
from pathlib import Path

import torch
import torch.nn as nn

from ddpwm.bench.common import changed_patches, finish_record, machine, paper_models, run_record
from ddpwm.bench.throughput import alternate
from ddpwm.models.precision import inference_copy
from ddpwm.utils.io import write_text_atomic

#: the releases' DDP_Predictor sizes (conf/predictor/ddp_predictor.yaml of HCPLab-SYSU/DDP-WM)
DDP_KWARGS = dict(
    history_fusion=dict(n_heads=4, dropout=0.1),
    localizer=dict(reduced_dim=192, num_layers=6, n_heads=3, mlp_dim=768, dropout=0.1, partition_precision=4),
    primary_predictor=dict(num_layers=6, n_heads=16, mlp_dim=2048, dropout=0.1),
    lrm=dict(n_heads=4, dropout=0.0),
)
#: DINO-WM's predictor (conf/predictor/vit.yaml of gaoyuezhou/dino_wm)
VIT_KWARGS = dict(depth=6, heads=16, mlp_dim=2048, dropout=0.1, emb_dropout=0.0, pool="mean")
DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}


def load_models_package(root: str | Path, alias: str):
    """Import ``<root>/models`` as the package ``alias`` (both releases call theirs ``models``)."""
    root = Path(root)
    init = root / "models" / "__init__.py"
    if not init.is_file():
        raise FileNotFoundError(f"{root} has no models/__init__.py: not a checkout of the release")
    if alias in sys.modules:
        return sys.modules[alias]
    spec = importlib.util.spec_from_file_location(alias, init, submodule_search_locations=[str(root / "models")])
    pkg = importlib.util.module_from_spec(spec)
    sys.modules[alias] = pkg
    spec.loader.exec_module(pkg)
    return pkg


@contextlib.contextmanager
def cuda_to(device: str):
    """``Tensor.to('cuda...')`` goes to ``device`` within the block (their Attention moves its mask to CUDA)."""
    orig = torch.Tensor.to

    def to(self, *args, **kwargs):
        if args and isinstance(args[0], str) and args[0].startswith("cuda"):
            args = (device,) + args[1:]
        return orig(self, *args, **kwargs)

    torch.Tensor.to = to
    try:
        yield
    finally:
        torch.Tensor.to = orig


def official_models(ddp_root: str | None, dino_root: str | None, device: str, num_hist: int = 3, num_patches: int = 196,
                    visual: int = 384, emb: int = 10) -> dict[str, nn.Module]:
    """{"official_ddpwm": DDP_Predictor, "official_dense": ViTPredictor} of the releases given, eval, no grad."""
    out = {}
    torch.manual_seed(0)
    if ddp_root:
        pkg = importlib.import_module(load_models_package(ddp_root, "_ref_ddp_wm_models").__name__ + ".ddp_predictor")
        with cuda_to(device):
            ddp = pkg.DDP_Predictor(d_visual=visual, d_action_embed=emb, d_proprio_embed=emb, num_frames=num_hist,
                                    num_patches=num_patches, training_stage="inference", **DDP_KWARGS)
        lrm_forward = ddp.lrm.forward
        ddp.lrm.forward = lambda *a, **k: lrm_forward(*a, **k).contiguous()
        ddp.localizer.register_forward_hook(lambda m, a, logits: torch.full_like(logits, -20.0))  # k = k_min = 32
        out["official_ddpwm"] = ddp
    if dino_root:
        vit = importlib.import_module(load_models_package(dino_root, "_ref_dino_wm_models").__name__ + ".vit")
        with cuda_to(device):
            out["official_dense"] = vit.ViTPredictor(num_patches=num_patches, num_frames=num_hist,
                                                      dim=visual + 2 * emb, **VIT_KWARGS)
    return {k: m.to(device).eval().requires_grad_(False) for k, m in out.items()}


def make_steps(ours: dict, theirs: dict, batch: int, dtype: str, device: str, changed: int = 32) -> dict:
    """No-argument callables of one step of each model at ``batch`` samples in ``dtype``."""
    dt = DTYPES[dtype]
    g = torch.Generator().manual_seed(0)
    steps = {}
    for kind, wm in ours.items():
        wm = inference_copy(wm.to(device), dt)  # the planner's fast path (itself in fp32)
        cfg = wm.cfg
        h = cfg.num_hist
        z = wm.encode_tokens(torch.randn(batch, h, cfg.num_patches, cfg.visual_dim, generator=g).to(device),
                             torch.randn(batch, h, cfg.proprio_dim, generator=g).to(device))
        action = torch.randn(batch, h, cfg.action_dim, generator=g).to(device, dt)

        def step(wm=wm, z=z, action=action, n=changed if kind == "ddpwm" else None):
            with torch.no_grad(), changed_patches(wm, n):
                wm.predict(z, action)
            if device.startswith("cuda"):
                torch.cuda.synchronize()

        steps[f"ours_{kind}"] = step
    for name, m in theirs.items():
        m = m.to(device=device, dtype=dt)
        x = torch.randn(batch, 3, 196, 404, generator=g).to(device, dt)
        inp = x if name == "official_ddpwm" else x.reshape(batch, 3 * 196, 404)

        def step(m=m, inp=inp):
            with torch.no_grad():
                m(inp)
            if device.startswith("cuda"):
                torch.cuda.synchronize()

        steps[name] = step
    return steps


PAIRS = (("ours_ddpwm", "official_ddpwm"), ("ours_dense", "official_dense"))


def run(ddp_root, dino_root, batches, dtypes, reps, device="cpu", on_result=None) -> dict:
    theirs = official_models(ddp_root, dino_root, device)
    kinds = tuple(k for k, o in (("ddpwm", "official_ddpwm"), ("dense", "official_dense")) if o in theirs)
    ours = paper_models("pusht", kinds=kinds)
    results = {"machine": machine(), "device": device, "reps": reps, "warmup": "one call at the timed batch",
               "task": "pusht", "num_hist": 3, "k": 32,
               "references": {k: _commit(p) for k, p in (("ddp_wm", ddp_root), ("dino_wm", dino_root)) if p},
               "runs": []}
    for batch in batches:
        for dtype in dtypes:
            steps = make_steps(ours, theirs, batch, dtype, device)
            load0 = os.getloadavg()[0]
            times = alternate(steps, reps, warm=steps)  # warm-up: each step once, at the timed batch
            run = {"batch": batch, "dtype": dtype, "load_average": [load0, os.getloadavg()[0]], "models": {}}
            for name, secs in times.items():
                run["models"][name] = {"seconds": secs, "median_s": statistics.median(secs),
                                       "samples_per_s": batch / statistics.median(secs)}
            results["runs"].append(run)
            if on_result:
                on_result(results)
    return results


def _commit(root: str) -> str:
    p = Path(root) / "REF_COMMIT"
    return p.read_text().strip() if p.is_file() else "unknown"


def ratios(results: dict) -> list[dict]:
    """Per run and pair: ours / theirs samples/s (ratio of medians), and each of ours over theirs in fp32."""
    fp32 = {r["batch"]: r for r in results["runs"] if r["dtype"] == "fp32"}
    rows = []
    for r in results["runs"]:
        m = r["models"]
        for ours, theirs in PAIRS:
            if ours in m and theirs in m:
                row = {"batch": r["batch"], "dtype": r["dtype"], "model": ours.split("_", 1)[1],
                       "ours": m[ours]["samples_per_s"], "theirs": m[theirs]["samples_per_s"],
                       "ratio": m[ours]["samples_per_s"] / m[theirs]["samples_per_s"],
                       "load_average": r["load_average"]}
                base = fp32.get(r["batch"])
                if base and theirs in base["models"]:
                    row["ratio_vs_theirs_fp32"] = m[ours]["samples_per_s"] / base["models"][theirs]["samples_per_s"]
                rows.append(row)
    return rows


def format_table(results: dict) -> str:
    lines = ["| model | batch | dtype | official samples/s | ddpwm samples/s | ddpwm / official | ddpwm / official fp32 "
             "| load average (start, end) |", "|---|---|---|---|---|---|---|---|"]
    names = {"ddpwm": "DDP-WM (DDP_Predictor)", "dense": "dense (DINO-WM ViTPredictor)"}
    for row in sorted(ratios(results), key=lambda r: (r["model"], r["batch"], r["dtype"] != "fp32")):
        vs = row.get("ratio_vs_theirs_fp32")
        lines.append(f"| {names[row['model']]} | {row['batch']} | {row['dtype']} | {row['theirs']:.2f} | "
                     f"{row['ours']:.2f} | {row['ratio']:.2f}x | {'' if vs is None else f'{vs:.2f}x'} | "
                     f"{row['load_average'][0]:.1f}, {row['load_average'][1]:.1f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m ddpwm.bench.official", description=__doc__.split("\n\n")[0])
    ap.add_argument("--ddp-wm", default=None, help="checkout of github.com/HCPLab-SYSU/DDP-WM")
    ap.add_argument("--dino-wm", default=None, help="checkout of github.com/gaoyuezhou/dino_wm")
    ap.add_argument("--batches", nargs="+", type=int, default=[32, 300])
    ap.add_argument("--dtypes", nargs="+", default=["fp32", "bf16"], choices=list(DTYPES))
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--json", default=None, help="write the raw figures here (atomically, after every run)")
    args = ap.parse_args(argv)
    if not (args.ddp_wm or args.dino_wm):
        ap.error("give --ddp-wm and/or --dino-wm (checkouts of the releases)")
    torch.set_num_threads(args.threads)
    header = run_record("python -m ddpwm.bench.official", argv)
    save = (lambda res: write_text_atomic(args.json, json.dumps({**header, **res}, indent=1) + "\n")) if args.json else None
    results = run(args.ddp_wm, args.dino_wm, args.batches, args.dtypes, args.reps, args.device, save)
    results = {**finish_record(header), **results}
    if save:
        save(results)
    print(format_table(results))
    return results


if __name__ == "__main__":
    main()

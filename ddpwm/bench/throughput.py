"""Single-step inference throughput (samples/s), DDP-WM vs the dense baseline (paper Table 3).

    python -m ddpwm.bench.throughput                                   # Push-T and Wall, batch 128 and 300
    python -m ddpwm.bench.throughput --tasks pusht --batches 128 --reps 5 --json tp.json
    python -m ddpwm.bench.throughput --localizer-ckpt outputs/wall/lrm/checkpoints/last.ckpt --data data/wall
    python -m ddpwm.bench.throughput --profile --tasks pusht --batches 128
    python -m ddpwm.bench.throughput --profile --model ddpwm=CKPT --model dense=same-scale --changed 17   # a trained one
    python -m ddpwm.bench.throughput --model dense=E/dense/checkpoints/last.ckpt --model ddpwm=E/lrm/checkpoints/last.ckpt \
        --localizer-ckpt E/lrm/checkpoints/last.ckpt --data DATA      # trained models of one experiment instead

One step = ``wm.predict(z, action)`` from a full history window (Push-T 3 x 196 tokens, Wall 1 x 196) on
paper-scale, randomly initialised models (the cost does not depend on the weights, only on k). Both models run
in the same process, alternating (the order flips every repetition), each timed call after an untimed warm-up;
the figure is the median of ``reps`` calls, in fp32, in the planner's bf16 fast path (``bf16``: the model cast
once, ``ddpwm.models.precision``) and optionally under bf16 autocast (``bf16-autocast``: per-op casts).

DDP-WM's cost depends on k = max(k_min, max changed count over the batch): it is measured at k = k_min (every
sample has k_min changed patches) and, given a trained localizer checkpoint and a dataset, at the k a trained
localizer actually produces: its per-sample changed counts on the validation split give, for random batches
of the benchmark size, the distribution of k; the throughput is measured at its median and 90th percentile.
Without a checkpoint that row says "not measured". ``--model dense=CKPT --model ddpwm=CKPT`` times the trained
models of one experiment (e.g. the CPU-scale ones, whose localizer then gives k at its own patch count) instead
of the paper-scale ones; the task is the checkpoints' env.

``--profile`` prints, for DDP-WM, the wall time of each part (module hooks) and the ops that dominate
(``torch.profiler``), to say where the time goes when the speedup falls short of the FLOP ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from contextlib import ExitStack, nullcontext
from pathlib import Path
from typing import Callable, Iterable

import numpy as np
import torch

from ddpwm.bench.common import (HISTORY_NEEDS_MODEL, at_history, changed_patches, checkpoint_models, finish_record,
                                machine, paper_models, run_record, step_inputs)
from ddpwm.models import DDPWM, WorldModel
from ddpwm.models.precision import inference_copy
from ddpwm.models.primary import sparse_size
from ddpwm.utils.io import write_text_atomic
from ddpwm.utils.memory import keep_host_memory

#: fp32; bf16: the planner's fast path (``ddpwm.models.precision.inference_copy``: the model cast to bf16 once, its
#: linears packed for oneDNN on CPUs with bf16 instructions); bf16-autocast: fp32 weights, cast per op
DTYPES = {"fp32": None, "bf16": None, "bf16-autocast": torch.bfloat16}


def _autocast(dtype: torch.dtype | None, device: torch.device):
    return nullcontext() if dtype is None else torch.autocast(device.type, dtype=dtype)


def make_step(wm: WorldModel, batch: int, dtype: str, changed: int | None, seed: int = 0) -> Callable[[], None]:
    """A no-argument callable running one timed prediction step of ``batch`` samples."""
    device = next(wm.parameters()).device
    if dtype == "bf16":
        wm = inference_copy(wm, torch.bfloat16)
    z, action = step_inputs(wm, batch, torch.Generator().manual_seed(seed))
    z = {k: v.to(device) for k, v in z.items()}
    action = action.to(device)
    ac = DTYPES[dtype]

    def step() -> None:
        with ExitStack() as stack:
            stack.enter_context(torch.no_grad())
            stack.enter_context(changed_patches(wm, changed, seed))
            stack.enter_context(_autocast(ac, device))
            wm.predict(z, action)
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    return step


def alternate(
    steps: dict[str, Callable[[], None]], reps: int, warm: dict[str, Callable[[], None]] | None = None
) -> dict[str, list[float]]:
    """Time each callable ``reps`` times, interleaved (the order flips every repetition) -> seconds per call.

    ``warm`` callables (same names) run once each, untimed, first: kernels, allocator and caches warm up.
    """
    names = list(steps)
    for n in names if warm is None else []:
        steps[n]()
    for n in (warm or {}):
        warm[n]()
    times = {n: [] for n in names}
    for r in range(reps):
        for n in names if r % 2 == 0 else names[::-1]:
            t0 = time.perf_counter()
            steps[n]()
            times[n].append(time.perf_counter() - t0)
    return times


def measure(
    models: dict[str, WorldModel],
    batch: int,
    dtype: str,
    ks: dict[str, int],
    reps: int = 3,
    warmup_batch: int | None = None,
) -> dict:
    """Throughput of dense and of DDP-WM at each named changed-patch count in ``ks``, alternating.

    Returns ``{"dense": {...}, "ddpwm@<name>": {...}, ...}`` with ``seconds`` (all calls), ``median_s``,
    ``samples_per_s`` (batch / median) and, for DDP-WM, ``changed`` and ``speedup`` over dense. The untimed
    warm-up runs each step once at ``warmup_batch`` samples (``None``: at the full batch).
    """
    def build(b):
        steps = {}
        if "dense" in models:
            steps["dense"] = make_step(models["dense"], b, dtype, None)
        if "ddpwm" in models:
            for name, n in ks.items():
                steps[f"ddpwm@{name}"] = make_step(models["ddpwm"], b, dtype, n)
        return steps

    steps = build(batch)
    times = alternate(steps, reps, None if warmup_batch is None else build(min(batch, warmup_batch)))
    out = {}
    for name, secs in times.items():
        med = statistics.median(secs)
        out[name] = {"seconds": secs, "median_s": med, "samples_per_s": batch / med}
        if name.startswith("ddpwm@"):
            out[name]["changed"] = ks[name.split("@", 1)[1]]
    if "dense" in out:
        for name, r in out.items():
            if name != "dense":
                r["speedup"] = r["samples_per_s"] / out["dense"]["samples_per_s"]
                r["paired_speedup"] = paired_speedup(out["dense"]["seconds"], r["seconds"])
    return out


def paired_speedup(dense_s: list[float], ddpwm_s: list[float]) -> float:
    """Median over repetitions of dense / DDP-WM seconds of the same repetition (adjacent in time, so a load
    change on a shared machine hits both); more robust than the ratio of the medians when the load drifts."""
    return statistics.median(d / s for d, s in zip(dense_s, ddpwm_s))


def k_distribution(counts: np.ndarray, batch: int, k_min: int, draws: int = 200, seed: int = 0) -> dict:
    """k = max(k_min, max changed count) over random batches of ``batch`` samples drawn from ``counts``."""
    rng = np.random.default_rng(seed)
    counts = np.asarray(counts)
    ks = np.array([sparse_size(counts[rng.integers(0, len(counts), batch)], k_min) for _ in range(draws)])
    return {
        "per_sample": {q: float(np.percentile(counts, p)) for q, p in (("p50", 50), ("p90", 90), ("max", 100))},
        "k_batch": {q: int(np.percentile(ks, p)) for q, p in (("p50", 50), ("p90", 90))},
        "samples": int(len(counts)),
    }


def profile_ddpwm(wm: DDPWM, batch: int, dtype: str, changed: int, top: int = 12) -> str:
    """Where a DDP-WM step spends its time: seconds per part (module hooks) and the top ops by self time."""
    from torch.profiler import ProfilerActivity, profile

    if dtype == "bf16":  # hook the modules of the copy that runs
        wm = inference_copy(wm, torch.bfloat16)
    step = make_step(wm, batch, dtype, changed)
    step()  # warm-up
    part_s: dict[str, float] = {}
    handles = []
    for name in ("proprio_encoder", "action_encoder", "fusion", "localizer", "primary", "lrm"):
        mod = getattr(wm, name, None)
        if mod is None:
            continue
        t0: list[float] = []
        handles.append(mod.register_forward_pre_hook(lambda m, a, t0=t0: t0.append(time.perf_counter())))
        handles.append(mod.register_forward_hook(
            lambda m, a, o, t0=t0, name=name: part_s.__setitem__(name, part_s.get(name, 0.0) + time.perf_counter() - t0.pop())))
    t = time.perf_counter()
    step()
    total = time.perf_counter() - t
    for h in handles:
        h.remove()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        step()
    lines = [f"DDP-WM step, batch {batch}, {dtype}, {changed} changed patches: {total:.3f} s"]
    for name, s in part_s.items():
        lines.append(f"  {name:16s} {s:8.3f} s  {100 * s / total:5.1f} %")
    lines.append(f"  {'outside parts':16s} {total - sum(part_s.values()):8.3f} s")
    lines.append(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=top))
    return "\n".join(lines)


def run(
    tasks: Iterable[str] = ("pusht", "wall"),
    batches: Iterable[int] = (128, 300),
    dtypes: Iterable[str] = ("fp32", "bf16"),
    reps: int = 3,
    warmup_batch: int | None = None,
    k_counts: dict[str, np.ndarray] | None = None,
    device: str = "cpu",
    models_for: Callable[[str], dict[str, WorldModel]] = paper_models,
    on_result: Callable[[dict], None] | None = None,
) -> dict:
    """Every (task, batch, dtype) measurement; ``k_counts[task]`` are trained-localizer changed counts."""
    results = {"machine": machine(), "reps": reps, "warmup_batch": warmup_batch, "runs": []}
    for task in tasks:
        models = {k: m.to(device) for k, m in models_for(task).items()}
        k_min = models["ddpwm"].cfg.primary.k_min
        for batch in batches:
            ks = {"k_min": k_min}
            kd = None
            if k_counts and task in k_counts:
                kd = k_distribution(k_counts[task], batch, k_min)
                ks.update({f"trained_{q}": v for q, v in kd["k_batch"].items()})
            for dtype in dtypes:
                load0 = os.getloadavg()[0]
                r = {"task": task, "batch": batch, "dtype": dtype, "k_min": k_min, "k_trained": kd,
                     "results": measure(models, batch, dtype, ks, reps, warmup_batch)}
                r["load_average"] = [load0, os.getloadavg()[0]]
                results["runs"].append(r)
                if on_result is not None:
                    on_result(results)
    return results


def format_table(results: dict) -> str:
    lines = ["| task | batch | dtype | dense samples/s | DDP-WM samples/s (k) | speedup (ratio of medians) | "
             "paired speedup (median of per-rep ratios) | raw seconds (dense; DDP-WM) |",
             "|---|---|---|---|---|---|---|---|"]
    order = {d: i for i, d in enumerate(DTYPES)}
    runs = sorted(results["runs"], key=lambda r: (r["task"], r["batch"], order.get(r["dtype"], 99)))
    for r in runs:
        res = r["results"]
        d = res.get("dense")
        for name, v in res.items():
            if name == "dense":
                continue
            k = sparse_size(np.array([v["changed"]]), r["k_min"])
            raw = f"{', '.join(f'{s:.2f}' for s in d['seconds'])}; {', '.join(f'{s:.2f}' for s in v['seconds'])}" if d else ""
            task = r["task"] + (f" [{r['source']}]" if "source" in r else "")
            lines.append(f"| {task} | {r['batch']} | {r['dtype']} | {d['samples_per_s']:.2f} | "
                         f"{v['samples_per_s']:.2f} ({name.split('@')[1]}: k={k}) | {v.get('speedup', float('nan')):.2f}x | "
                         f"{paired_speedup(d['seconds'], v['seconds']) if d else float('nan'):.2f}x | {raw} |")
    missing = sorted({r["task"] for r in runs if r["k_trained"] is None})
    if missing:
        lines += ["", f"k from a trained localizer: not measured for {', '.join(missing)} (no --localizer-ckpt)."]
    return "\n".join(lines)


def localizer_counts(ckpt: str, data: str, samples: int, seed: int) -> np.ndarray:
    """Per-sample changed-patch counts of a trained localizer on the validation split of ``data``."""
    from ddpwm.checkpoints import load_ddpwm_checkpoint
    from ddpwm.data.windows import validation_windows

    wm, meta = load_ddpwm_checkpoint(ckpt, need="localizer")
    counts = []
    h = int(meta["data"]["num_hist"])
    for win in validation_windows(data, meta, num_frames=h + 1, samples=samples, seed=seed):
        with torch.no_grad():
            z = wm.encode(win["visual"][:, :h], win["proprio"][:, :h])
            tokens = wm.tokens(z, win["action"])  # (B, h, N, D), each frame with the action leading from it
            counts.append(wm.mask(wm.localize(wm.fuse(tokens))).sum(1).numpy())
    return np.concatenate(counts)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m ddpwm.bench.throughput", description=__doc__.split("\n\n")[0])
    ap.add_argument("--tasks", nargs="+", default=["pusht", "wall"])
    ap.add_argument("--batches", nargs="+", type=int, default=[128, 300])
    ap.add_argument("--dtypes", nargs="+", default=["fp32", "bf16"], choices=list(DTYPES))
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--warmup-batch", type=int, default=0, help="batch of the untimed warm-up call (0: the timed batch)")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--localizer-ckpt", default=None, help="trained DDP-WM checkpoint (stage localizer or later)")
    ap.add_argument("--data", default=None, help="dataset folder whose validation split the localizer is run on")
    ap.add_argument("--k-samples", type=int, default=512, help="validation windows for the k distribution")
    ap.add_argument("--profile", action="store_true",
                    help="profile DDP-WM (the paper-scale one, or --model ddpwm=CKPT's) instead of timing")
    ap.add_argument("--changed", type=int, default=None, help="changed patches of the profiled step (default: k_min)")
    ap.add_argument("--history", type=int, default=None,
                    help="with --model: both models rebuilt at this history, randomly initialised (common.at_history)")
    ap.add_argument("--json", default=None, help="write the raw figures here (atomically, after every run)")
    ap.add_argument("--model", action="append", default=[], metavar="KIND=CKPT",
                    help="time trained checkpoints instead of paper-scale models: dense=... and ddpwm=... (stage lrm)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    keep_host_memory()  # as the planner (and run_record) do
    models_for = paper_models
    if args.model:
        models_for, task = checkpoint_models(args.model, ap.error)
        args.tasks = [task]
        if args.history is not None:
            models = at_history(models_for(task), args.history)
            models_for = lambda _task: models
    elif args.history is not None:
        ap.error(HISTORY_NEEDS_MODEL)
    if args.profile:
        for task in args.tasks:
            wm = (models_for if args.model else lambda t: paper_models(t, kinds=("ddpwm",)))(task)["ddpwm"]
            for b in args.batches:
                for dt in args.dtypes:
                    print(profile_ddpwm(wm, b, dt, args.changed or wm.cfg.primary.k_min))
        return {}
    k_counts = None
    if args.localizer_ckpt:
        if not args.data:
            ap.error("--localizer-ckpt needs --data (the dataset whose validation split it runs on)")
        from ddpwm.checkpoints import load_ddpwm_checkpoint

        meta = load_ddpwm_checkpoint(args.localizer_ckpt, need="localizer", attach_encoder=False)[1]
        env = meta["data"]["env_id"].lower()
        task = next((t for t in args.tasks if t in env), None)
        if task is None:
            ap.error(f"--localizer-ckpt is a {meta['data']['env_id']} checkpoint; none of --tasks {args.tasks}")
        n_ckpt, n_bench = meta["model"]["num_patches"], models_for(task)["ddpwm"].cfg.num_patches
        if n_ckpt != n_bench:
            ap.error(f"--localizer-ckpt has {n_ckpt} patches, the paper-scale benchmark model {n_bench}: its changed "
                     f"counts do not transfer (print them with ddpwm.bench.throughput.localizer_counts instead)")
        k_counts = {task: localizer_counts(args.localizer_ckpt, args.data, args.k_samples, seed=0)}
    header = run_record("python -m ddpwm.bench.throughput", argv)
    save = (lambda res: write_text_atomic(args.json, json.dumps({**header, **res}, indent=1) + "\n")) if args.json else None
    results = run(args.tasks, args.batches, args.dtypes, args.reps, args.warmup_batch or None, k_counts, args.device,
                  models_for=models_for, on_result=save)
    results = {**finish_record(header), **results}
    if args.model:
        results["models"] = dict(m.split("=", 1) for m in args.model)
    if args.localizer_ckpt:
        results["localizer_ckpt"] = str(Path(args.localizer_ckpt))
    if save:
        save(results)
    print(format_table(results))
    return results


if __name__ == "__main__":
    main()

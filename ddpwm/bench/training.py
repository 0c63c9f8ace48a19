"""Training throughput of every stage at the Push-T paper config: ``python -m ddpwm.bench.training``.

Measures training samples/s (forward + backward + AdamW step of a stage's ``shared_step``, no data loading) on
*synthetic* batches shaped like Push-T at the paper's scale: windows of num_hist + 1 = 4 frames of 196 DINOv2
ViT-S/14 tokens (dim 384, so 404-d model tokens), 10-d model-step actions, 4-d proprio, and 196 px frames with a
moving square for the pixel labels. The tokens come as from the feature cache (the encoder does not run).

The stages are the real LightningModules, chained through real checkpoints (stage 2 loads stage 1, stage 3
loads stage 2). The sparse stages run at the paper's operating point k = k_min = 32: the benchmark sets the
localizer's output bias so no patch is flagged (the primary predictor's cost depends only on k, not on which
slots are foreground). The issue target: localizer + primary cost at most 1/5 of the dense baseline per sample.

Two figures per stage: samples per wall-clock second, and samples per second of this process's CPU time, which
is what a step costs even when other processes share the cores (run with ``--threads 1`` for the single-core
cost). The stage's history mode matters: ``history=all`` (the reference) trains h = 1..3 per window, i.e. three
localizer / primary passes per sample, like the dense baseline's three teacher-forced targets; ``history=last``
trains h = 3 only.

    python -m ddpwm.bench.training [--batch 8] [--steps 5] [--history all last] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import torch

from ddpwm.training.ddpwm_stages import LocalizerModule, LRMModule, PrimaryModule
from ddpwm.training.decoder_stage import DecoderModule
from ddpwm.training.dense_stage import DenseModule

PUSHT = {"env_id": "ddpwm/PushT-v0", "frameskip": 5, "num_hist": 3, "action_dim": 2, "proprio_dim": 4}
# DINOv2 ViT-S/14 at 196 px: 384-d tokens, 14 x 14 patches. One layer: the encoder is built (for its sizes and
# cache key) but never run, since the batches carry cached tokens.
ENCODER = {"kind": "dinov2", "pretrained": False, "image_size": 196, "arch": {"num_hidden_layers": 1}}
OPTIMIZER = {"_target_": "torch.optim.AdamW", "_partial_": True, "lr": 7e-4, "weight_decay": 0.01}
DDPWM_MODEL = {"kind": "ddpwm"}  # the DDPWMConfig defaults are the Appendix D dims
DENSE_MODEL = {"kind": "dense"}  # DINO-WM: 6 layers, 16 heads of 64, MLP 2048
DECODER_MODEL = {"kind": "decoder"}


def synthetic_batch(batch: int, generator: torch.Generator) -> dict[str, torch.Tensor]:
    """A Push-T-shaped window batch (T = 4 frames): cached tokens, frames with a moving square, proprio, action."""
    T, N, D, S = PUSHT["num_hist"] + 1, 196, 384, 196
    visual = torch.full((batch, T, 3, S, S), 240, dtype=torch.uint8)
    for b in range(batch):
        x, y = torch.randint(20, 140, (2,), generator=generator).tolist()
        for t in range(T):
            visual[b, t, :, y : y + 28, x + 6 * t : x + 6 * t + 28] = 40
    return {
        "tokens": torch.randn(batch, T, N, D, generator=generator),
        "visual": visual,
        "proprio": torch.randn(batch, T, PUSHT["proprio_dim"], generator=generator),
        "action": torch.randn(batch, T - 1, PUSHT["frameskip"] * PUSHT["action_dim"], generator=generator),
    }


def save_stage(module, path: Path) -> str:
    """A stage checkpoint with what the next stage reads (hyperparameters + state dict), as Lightning writes it."""
    torch.save({"hyper_parameters": dict(module.hparams), "state_dict": module.state_dict()}, path)
    return str(path)


def time_training(module, batch: dict, steps: int, warmup: int = 1, device: str = "cpu") -> tuple[float, float]:
    """(wall, CPU) seconds per training step (shared_step + backward + optimizer step), medians over ``steps``.

    The CPU time of this process is what the step costs even on a busy machine (other processes inflate the
    wall time); with one torch thread it is the single-core cost.
    """
    module.to(device).train()
    batch = {k: v.to(device) for k, v in batch.items()}
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    module.log = module.log_dict = lambda *a, **k: None  # no Trainer: logging is not what is measured
    opt = module.configure_optimizers()
    wall, cpu = [], []
    for i in range(warmup + steps):
        t0, c0 = time.perf_counter(), time.process_time()
        loss = module.shared_step(batch, "train")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sync()
        if i >= warmup:
            wall.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
    return sorted(wall)[len(wall) // 2], sorted(cpu)[len(cpu) // 2]


def build_chain(history: str, tmp: Path):
    common = dict(encoder=ENCODER, settings=PUSHT, optimizer=OPTIMIZER, history=history)
    loc = LocalizerModule(model=DDPWM_MODEL, **common)
    with torch.no_grad():  # k = k_min: no patch flagged (see the module docstring)
        loc.model.localizer.head[-1].bias.fill_(-20.0)
    prim = PrimaryModule(model=DDPWM_MODEL, init_from=save_stage(loc, tmp / f"loc-{history}.ckpt"), **common)
    lrm = LRMModule(model=DDPWM_MODEL, init_from=save_stage(prim, tmp / f"prim-{history}.ckpt"), **common)
    return {"localizer": loc, "primary": prim, "lrm": lrm}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(prog="python -m ddpwm.bench.training", description=__doc__.split("\n")[0])
    p.add_argument("--batch", type=int, default=8, help="windows per step (paper: 64; samples/s hardly depends on it)")
    p.add_argument("--steps", type=int, default=5, help="timed steps per stage (median reported)")
    p.add_argument("--history", nargs="+", default=["all", "last"], choices=["all", "last"])
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    p.add_argument("--device", default="cpu", help="cpu or cuda[:i]")
    p.add_argument("--skip-decoder", action="store_true")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    batch = synthetic_batch(args.batch, torch.Generator().manual_seed(0))
    results = {"config": "Push-T paper scale: 4-frame windows (history 3) x 196 tokens x 384 (+20), synthetic",
               "batch": args.batch, "threads": torch.get_num_threads(), "machine": platform.processor() or
               platform.machine(), "cpus": os.cpu_count(), "device": args.device,
               "load_average_at_start": os.getloadavg()[0], "samples_per_s": {}}
    sps = results["samples_per_s"]
    print(f"{results['config']}; batch {args.batch}; device {args.device}; {results['threads']} torch threads; "
          f"{os.cpu_count()} CPUs; load average {results['load_average_at_start']:.1f}")
    sps_cpu = results["samples_per_cpu_s"] = {}

    def measure(key, module, label):
        wall, cpu = time_training(module, batch, args.steps, device=args.device)
        sps[key], sps_cpu[key] = args.batch / wall, args.batch / cpu
        print(f"  {label:<28} {sps[key]:9.2f} samples/s   {sps_cpu[key]:9.2f} samples/CPU-s")

    print(f"  {'stage':<28} {'wall clock':>19}   {'process CPU time':>21}")
    with tempfile.TemporaryDirectory() as tmp:
        for history in args.history:
            for name, module in build_chain(history, Path(tmp)).items():
                measure(f"{name}[history={history}]", module, f"{name} (history={history})")
                del module
    measure("dense", DenseModule(model=DENSE_MODEL, encoder=ENCODER, settings=PUSHT, optimizer=OPTIMIZER),
            "dense (DINO-WM)")
    if not args.skip_decoder:
        measure("decoder", DecoderModule(model=DECODER_MODEL, encoder=ENCODER, settings=PUSHT, optimizer=OPTIMIZER),
                "decoder (4 frames, 224 px)")
    for name, table in (("", sps), ("_cpu_time", sps_cpu)):
        ratios = results[f"cost_ratio_localizer_plus_primary_over_dense{name}"] = {}
        for history in args.history:
            per_sample = 1 / table[f"localizer[history={history}]"] + 1 / table[f"primary[history={history}]"]
            ratios[history] = per_sample * table["dense"]
            verdict = "meets" if ratios[history] <= 0.2 else "misses"
            print(f"  (localizer + primary) / dense cost per sample, history={history}, "
                  f"{'CPU time' if name else 'wall clock'}: {ratios[history]:.3f} ({verdict} the 1/5 target)")
    results["load_average_at_end"] = os.getloadavg()[0]
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main()

"""The accuracy guard of the bf16 fast path: rollouts of the fast path against the same model in fp32.

    python -m ddpwm.bench.accuracy --json docs/results/bench/accuracy.json         # paper-scale, random weights
    python -m ddpwm.bench.accuracy --ckpt E/lrm/checkpoints/last.ckpt --data DATA   # a trained model, real frames

Paper-scale models (random weights, seeded fixed inputs, history 3 for Push-T and 1 for Wall, horizon 5): with
DDP-WM's localizer pinned (``changed_patches``, the same patches in both precisions, so the figure is the error of
the arithmetic) and with the random localizer's own masks (then a patch flagged in one precision and not in the
other adds its whole change; ``mask_agreement`` says how often the masks agree). ``--ckpt``: a trained checkpoint
on seeded validation windows of ``--data`` (its own localizer). Figures per predicted step
(``ddpwm.models.precision.token_error``): relative RMS error of the visual tokens, max and mean absolute error.
"""

from __future__ import annotations

import argparse
import json

import torch

from ddpwm.bench.common import changed_patches, finish_record, paper_models, run_record
from ddpwm.models.precision import inference_copy, token_error
from ddpwm.utils.io import write_text_atomic

HORIZON = 5


def random_case(wm, batch: int, horizon: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    cfg, h = wm.cfg, wm.cfg.num_hist
    z = wm.encode_tokens(torch.randn(batch, h, cfg.num_patches, cfg.visual_dim, generator=g),
                         torch.randn(batch, h, cfg.proprio_dim, generator=g))
    hist = torch.randn(batch, h - 1, cfg.action_dim, generator=g) if h > 1 else None
    return z, torch.randn(batch, horizon, cfg.action_dim, generator=g), hist


@torch.no_grad()
def mask_agreement(ref, fast, z, actions, hist) -> float:
    """Fraction of (sample, patch) mask decisions on which the two precisions agree at the first step."""
    h = z["visual"].shape[1]
    acts = actions[:, :1] if hist is None else torch.cat([hist, actions[:, :1]], 1)
    masks = [m.mask(m.localize(m.fuse(m.tokens(z, acts[:, -h:])))) for m in (ref, fast)]
    return float((masks[0] == masks[1]).float().mean())


def paper_rows(tasks, batch: int, seed: int) -> list[dict]:
    rows = []
    for task in tasks:
        for kind, wm in paper_models(task).items():
            fast = inference_copy(wm, torch.bfloat16)
            z, actions, hist = random_case(wm, batch, HORIZON, seed)
            if kind == "ddpwm":
                for pinned in (True, False):
                    with changed_patches(wm, 32 if pinned else None, seed), changed_patches(fast, 32 if pinned else None, seed):
                        err = token_error(wm, fast, z, actions, hist)
                    row = {"task": task, "kind": kind, "localizer": "pinned (32 patches)" if pinned else "own (random init)",
                           "batch": batch, **err}
                    if not pinned:
                        row["mask_agreement"] = mask_agreement(wm, fast, z, actions, hist)
                    rows.append(row)
            else:
                rows.append({"task": task, "kind": kind, "localizer": "-", "batch": batch,
                             **token_error(wm, fast, z, actions, hist)})
    return rows


def checkpoint_rows(ckpt: str, data: str, samples: int, seed: int) -> list[dict]:
    from ddpwm.checkpoints import load_world_model
    from ddpwm.data.windows import validation_windows

    wm, meta = load_world_model(ckpt)
    wm.eval()
    fast = inference_copy(wm, torch.bfloat16)
    h = int(meta["data"]["num_hist"])
    win = next(validation_windows(data, meta, num_frames=h + HORIZON, samples=samples, seed=seed, batch_size=samples))
    with torch.no_grad():
        z = wm.encode(win["visual"][:, :h], win["proprio"][:, :h])
    z = {k: v.float() for k, v in z.items()}
    hist = win["action"][:, : h - 1] if h > 1 else None
    actions = win["action"][:, h - 1 :]
    row = {"task": meta["data"]["env_id"], "kind": meta["kind"], "localizer": "trained", "batch": samples,
           "checkpoint": ckpt, **token_error(wm, fast, z, actions, hist)}
    if meta["kind"] == "ddpwm":
        row["mask_agreement"] = mask_agreement(wm, fast, z, actions, hist)
    return [row]


def format_table(rows: list[dict]) -> str:
    lines = ["| task | model | localizer | batch | rel. RMS error per step | max abs error per step | mask agreement |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        rel = ", ".join(f"{v:.2e}" for v in r["rel_rms"])
        mx = ", ".join(f"{v:.3f}" for v in r["max_abs"])
        agree = f"{r['mask_agreement']:.4f}" if "mask_agreement" in r else "-"
        lines.append(f"| {r['task']} | {r['kind']} | {r['localizer']} | {r['batch']} | {rel} | {mx} | {agree} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m ddpwm.bench.accuracy", description=__doc__.split("\n\n")[0])
    ap.add_argument("--tasks", nargs="+", default=["pusht", "wall"])
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--ckpt", default=None, help="a trained stage checkpoint (lrm / dense) instead of paper models")
    ap.add_argument("--data", default=None, help="the dataset whose validation windows --ckpt runs on")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.ckpt and not args.data:
        ap.error("--ckpt needs --data")
    record = run_record("python -m ddpwm.bench.accuracy", argv)
    rows = (checkpoint_rows(args.ckpt, args.data, args.batch, args.seed) if args.ckpt
            else paper_rows(args.tasks, args.batch, args.seed))
    record = {**finish_record(record), "horizon": HORIZON, "rows": rows}
    print(format_table(rows))
    if args.json:
        write_text_atomic(args.json, json.dumps(record, indent=1) + "\n")
    return record


if __name__ == "__main__":
    main()

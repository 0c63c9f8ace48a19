"""5-step open-loop pixel error with one frozen decoder (paper Tables 4-5, Appendix F protocol).

    python -m ddpwm.analysis.openloop --ckpt dense=outputs/wall/dense/checkpoints/last.ckpt \
        --ckpt naive_sparse=outputs/wall/primary/checkpoints/last.ckpt --ckpt ddpwm=outputs/wall/lrm/checkpoints/last.ckpt \
        --decoder outputs/wall/decoder/checkpoints/last.ckpt --data data/wall --out runs/openloop

Appendix F: a fixed-seed sample of ``--samples`` validation windows (400 in the paper); each model rolls out
``--steps`` (5) model steps open loop from the observed frames with the dataset's actions; the features of the
last predicted frame go through the same frozen pixel decoder; the decoded image is compared with the
ground-truth frame resized to the decoder's output size, and a pixel counts as an error when its absolute
difference, max over RGB in [0, 1] units, exceeds ``--threshold`` (task-agnostic, 0.1 by default). The score is
the mean error-pixel count per window. Every model gets the same windows; a model with a shorter history uses
the last ``num_hist`` observed frames. ``decoder_floor`` is the same count for the decoded *true* features of
that frame: what the decoder alone contributes. Beside it, ``latent_mse`` gives each model's mean squared error
of the predicted visual tokens against the encoder's tokens of the true frames, per open-loop step (1..steps):
where pixel counts are dominated by the decoder, it says at which step a model's predictions drift (with its
standard error over the windows, ``latent_mse_stderr``); and
``proprio_mse``, the same for the predicted proprio in z-scored units (``StepEmbedding.invert`` of the predicted
embedding against the true frame's z-scored proprio: what a planner's proprio term in z-scored units sees), and
``proprio_mse_by_dim`` per step and proprio dim. Without
``--decoder`` only ``latent_mse`` is measured (no pixel counts). Writes ``openloop.json`` and ``openloop.md``
into ``--out``.
"""

from __future__ import annotations

import argparse

import torch

from ddpwm.analysis.common import markdown_table, named_paths, run_dir, same_task, write_json
from ddpwm.checkpoints import load_decoder, load_world_model
from ddpwm.data.windows import validation_windows
from ddpwm.models import images_to_target
from ddpwm.utils.io import write_text_atomic


def error_pixels(decoded: torch.Tensor, target: torch.Tensor, threshold: float) -> torch.Tensor:
    """decoded / target (B, 3, S, S) in [-1, 1] -> count of pixels whose max-over-RGB |error| in [0, 1] units
    exceeds ``threshold``: (B,)."""
    err = (decoded.clamp(-1, 1) - target).abs().amax(dim=1) / 2.0  # (B, S, S)
    return (err > threshold).flatten(1).sum(1)


def evaluate(ckpts: dict[str, str], decoder_path: str | None, data: str, samples: int = 400, steps: int = 5,
             threshold: float = 0.1, seed: int = 0, batch_size: int = 16,
             episodes: tuple[int, int] | None = None) -> dict:
    """Mean error-pixel count of each named world-model checkpoint (and of the decoder alone) and the token MSE
    per open-loop step; with ``decoder_path=None`` the token MSE only (pixel figures are None). ``episodes``:
    windows from those episode positions instead of the validation split."""
    models = {name: load_world_model(path) for name, path in ckpts.items()}
    decoder = load_decoder(decoder_path)[0] if decoder_path is not None else None
    metas = [m for _, m in models.values()]
    ref = same_task({name: m for name, (_, m) in models.items()}, ckpts)
    h = max(int(m["data"]["num_hist"]) for m in metas)
    counts = {name: [] for name in models}
    latent = {name: [] for name in models}  # per window batch: (B, steps) token MSE
    proprio = {name: [] for name in models}  # per window batch: (B, steps, P) z-scored proprio squared error
    floor = []
    for win in validation_windows(data, ref, h + steps, samples, seed, batch_size, episodes=episodes):
        vis, pro, act = win["visual"], win["proprio"], win["action"]  # (B, h+steps, ...), act (B, h+steps-1, Da)
        any_wm = next(iter(models.values()))[0]
        with torch.no_grad():
            true_future = any_wm.encoder(vis[:, h:].flatten(0, 1)).unflatten(0, (vis.shape[0], steps))  # (B, steps, N, Dv)
            true_last = true_future[:, -1]  # (B, N, Dv)
            if decoder is not None:
                size = decoder(true_last[:1]).shape[-1]
                target = images_to_target(vis[:, -1], size)  # (B, 3, S, S)
                floor.append(error_pixels(decoder(true_last), target, threshold))
            for name, (wm, meta) in models.items():
                hw = int(meta["data"]["num_hist"])
                z0 = wm.encode(vis[:, h - hw : h], pro[:, h - hw : h])
                hist = act[:, h - hw : h - 1] if hw > 1 else None
                pred = wm.rollout(z0, act[:, h - 1 : h - 1 + steps], hist_actions=hist)
                if decoder is not None:
                    counts[name].append(error_pixels(decoder(pred["visual"][:, -1]), target, threshold))
                latent[name].append((pred["visual"].float() - true_future.float()).pow(2).mean(dim=(2, 3)))
                pro_pred = wm.proprio_encoder.invert(pred["proprio"])  # (B, steps, P), z-scored as the model's input
                proprio[name].append((pro_pred - pro[:, h : h + steps].float()).pow(2))
    def stat(c: list[torch.Tensor], fn: str) -> float | None:
        return float(getattr(torch.cat(c).float(), fn)()) if c else None

    latent = {name: torch.cat(v) for name, v in latent.items()}  # (windows, steps)
    res = {name: {"error_pixels_mean": stat(c, "mean"), "error_pixels_std": stat(c, "std"),
                  "latent_mse": [float(v) for v in latent[name].mean(0)],
                  # over the windows, which every model shares: differences between models are paired, so this
                  # unpaired error is the conservative one
                  "latent_mse_stderr": [float(v) for v in latent[name].std(0) / len(latent[name]) ** 0.5],
                  "proprio_mse": [float(v) for v in torch.cat(proprio[name]).mean(dim=(0, 2))],
                  "proprio_mse_by_dim": [[float(v) for v in step] for step in torch.cat(proprio[name]).mean(0)],
                  # the scale the embedding-space cost sees the proprio at (a small one: the proprio hardly counts)
                  "proprio_embedding_singular_values": [float(v) for v in torch.linalg.svdvals(
                      models[name][0].proprio_encoder.proj.weight.detach().float())],
                  "action_embedding_singular_values": [float(v) for v in torch.linalg.svdvals(
                      models[name][0].action_encoder.proj.weight.detach().float())],
                  "kind": models[name][1]["kind"], "checkpoint": models[name][1]["path"]} for name, c in counts.items()}
    return {
        "results": res,
        "decoder_floor": stat(floor, "mean"),
        "decoder": None if decoder_path is None else str(decoder_path),
        "decoder_output_px": None if decoder is None else int(size),
        "samples": samples, "steps": steps, "threshold": threshold, "seed": seed,
        "data": str(data), "episodes": "validation split" if episodes is None else list(episodes),
    }


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ckpt", action="append", required=True, metavar="NAME=PATH",
                    help="a world-model checkpoint (stage dense, primary = naive sparse, or lrm = DDP-WM); repeat")
    ap.add_argument("--decoder", default=None,
                    help="the frozen pixel decoder's checkpoint (stage decoder); without it, token MSE only")
    ap.add_argument("--data", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--samples", type=int, default=400)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--threshold", type=float, default=0.1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--episodes", default=None, metavar="A:B",
                    help="windows from the episodes at positions A..B-1 (default: the validation split)")
    args = ap.parse_args(argv)
    ckpts = named_paths(ap, args.ckpt)
    episodes = None
    if args.episodes is not None:
        try:
            a, b = (int(v) for v in args.episodes.split(":"))
        except ValueError:
            ap.error(f"--episodes {args.episodes!r}: expected A:B, two integers")
        episodes = (a, b)
    res = evaluate(ckpts, args.decoder, args.data, args.samples, args.steps, args.threshold, args.seed,
                   args.batch_size, episodes)
    na = "n/a (no --decoder)"
    rows = [[n, r["kind"], na if r["error_pixels_mean"] is None else r["error_pixels_mean"],
             "" if r["error_pixels_std"] is None else r["error_pixels_std"],
             " / ".join(f"{v:.4f}" for v in r["latent_mse"]), " / ".join(f"{v:.4f}" for v in r["proprio_mse"])]
            for n, r in res["results"].items()]
    rows.append(["decoder floor (true features)", "-", na if res["decoder_floor"] is None else res["decoder_floor"], "",
                 "", ""])
    table = markdown_table(["model", "kind", f"error pixels (step {args.steps}), mean", "std",
                            f"token MSE, steps 1..{args.steps}", "proprio MSE (z-scored)"], rows)
    out = run_dir(args.out)
    write_json(out / "openloop.json", res)
    where = f"episodes {args.episodes}" if episodes else "the validation episodes"
    write_text_atomic(out / "openloop.md", f"# {args.steps}-step open-loop pixel error\n\n{table}\n\n"
                      f"{args.samples} windows of {where}, seed {args.seed}, |error| > {args.threshold} (max over RGB, "
                      + (f"[0, 1] units) on {res['decoder_output_px']} px decoded frames\n" if res["decoder"] is not None
                         else "[0, 1] units); no decoder: token MSE only\n"))
    print(table)
    return res


if __name__ == "__main__":
    main()

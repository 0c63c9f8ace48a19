"""PCA of background updates: ground truth vs the LRM's predictions (paper Appendix A, Figure 6).

    python -m ddpwm.analysis.bg_pca --ckpt outputs/pusht/lrm/checkpoints/last.ckpt --data data/pusht --out runs/pca
    python -m ddpwm.analysis.bg_pca --encoder tcidm=enc_a.pt --encoder jepa=enc_b.pt --data data/pusht --out runs/pca

With ``--encoder`` (repeatable, ``label=path`` of an ``encoder=ssl`` checkpoint, or ``label=random`` for an
untrained encoder of the first checkpoint's shape) no world model is involved: the background is the set of
patches whose pixels did not change over one model step (``--frameskip`` env steps; the sparsity term's
``changed_patches``), and the update of each is that encoder's ``z_{t+1} - z_t``. Encoders trained with
different objectives on the same frames then show whether a low-rank background update comes from the world or
from the objective.

For seeded validation windows, one DDP-WM step from the observed history: at every background patch (not
flagged by the localizer) the ground-truth update is ``z_{t+1} - z_t`` of the visual token, the LRM's is its
predicted next token minus ``z_t``. Each set of update vectors (one row per background patch of every window)
is centred and decomposed (SVD); the plot shows the cumulative explained variance of the first
``--components`` principal components of both, and the JSON/MD give how many components reach 90/95/99 %.
Writes ``bg_pca.png``, ``bg_pca.json`` and ``bg_pca.md`` into ``--out``.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from ddpwm.analysis.common import markdown_table, named_paths, run_dir, save_figure, write_json
from ddpwm.checkpoints import load_ddpwm_checkpoint
from ddpwm.data.reader import TrajectoryDataset
from ddpwm.data.split import split_episodes
from ddpwm.data.windows import validation_windows
from ddpwm.models.encoders.ssl import SSLViT, changed_patches, load_encoder_checkpoint
from ddpwm.envs import ENV_IDS
from ddpwm.utils.io import write_text_atomic
from ddpwm.utils.results import append_record

ENV_NAMES = {v: k for k, v in ENV_IDS.items()}  # gymnasium id -> task name

LEVELS = (0.9, 0.95, 0.99)


def explained_variance(x: torch.Tensor) -> np.ndarray:
    """Cumulative explained-variance ratio of the principal components of the rows of x (M, D)."""
    x = x.double() - x.double().mean(0, keepdim=True)
    s = torch.linalg.svdvals(x)
    var = s.pow(2)
    return (var.cumsum(0) / var.sum().clamp_min(1e-30)).numpy()


def components_for(cum: np.ndarray, level: float) -> int:
    return int(np.searchsorted(cum, level) + 1)


def updates(ckpt: str, data: str, samples: int = 200, seed: int = 0, batch_size: int = 16):
    """Ground-truth and LRM-predicted background update vectors: two (M, Dv) tensors."""
    wm, meta = load_ddpwm_checkpoint(ckpt, need="lrm")
    h = int(meta["data"]["num_hist"])
    gt, pred = [], []
    for win in validation_windows(data, meta, h + 1, samples, seed, batch_size):
        with torch.no_grad():
            z = wm.encode(win["visual"], win["proprio"])  # (B, h+1, N, Dv)
            out = wm.step(wm.tokens({k: v[:, :h] for k, v in z.items()}, win["action"]))
        bg = ~out["mask"]  # (B, N)
        cur, nxt = z["visual"][:, h - 1], z["visual"][:, h]
        gt.append((nxt - cur)[bg])
        pred.append((out["next"][..., : wm.visual_dim] - cur)[bg])
    return torch.cat(gt), torch.cat(pred), meta


def frame_pairs(data: str, frameskip: int, samples: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """``samples`` seeded frame pairs one model step apart from the validation episodes of ``data`` (the
    DataModule's split): two (M, 3, S, S) uint8 tensors."""
    ds = TrajectoryDataset(data)
    _, val = split_episodes(len(ds), 0.1, 42)
    lengths = np.asarray(ds.episode_lengths)
    val = val[lengths[val] > frameskip]
    if len(val) == 0:
        raise ValueError(f"{data}: no validation episode longer than frameskip={frameskip} steps")
    rng = np.random.default_rng(seed)
    a, b = [], []
    for i in rng.choice(val, size=samples):
        t = int(rng.integers(0, lengths[i] - frameskip))
        f = ds.frames(int(i), [t, t + frameskip])  # (2, S, S, 3)
        a.append(f[0])
        b.append(f[1])
    def to_t(x):
        return torch.from_numpy(np.stack(x)).permute(0, 3, 1, 2).contiguous()

    return to_t(a), to_t(b)


def encoder_updates(encoder: torch.nn.Module, before: torch.Tensor, after: torch.Tensor, threshold: float = 0.02,
                    batch_size: int = 32) -> torch.Tensor:
    """An encoder's token updates ``z(after) - z(before)`` at the patches whose pixels did not change: (M', D)."""
    out = []
    for i in range(0, len(before), batch_size):
        x, y = before[i : i + batch_size], after[i : i + batch_size]
        with torch.no_grad():
            dz = encoder(y) - encoder(x)  # (B, N, D)
        moved = changed_patches(x, y, encoder.image_size, encoder.patch_size, threshold)  # (B, N)
        out.append(dz[~moved].float())
    return torch.cat(out)


def encoder_main(args: argparse.Namespace, paths: dict[str, str]) -> dict:
    """Appendix A for encoders alone: ``paths`` label -> encoder.pt (or "random")."""
    encoders: dict[str, torch.nn.Module] = {}
    first = None
    for label, path in paths.items():
        if path == "random":
            encoders[label] = path  # built once the first checkpoint's shape is known
            continue
        enc, _ = load_encoder_checkpoint(path)
        first = first or enc.cfg
        encoders[label] = enc
    if first is None:
        raise ValueError("--encoder: give at least one checkpoint (label=random takes its shape)")
    encoders = {k: (SSLViT(first).freeze() if v == "random" else v) for k, v in encoders.items()}
    before, after = frame_pairs(args.data, args.frameskip, args.samples, args.seed)
    vecs = {k: encoder_updates(e, before, after) for k, e in encoders.items()}
    curves = {k: explained_variance(v) for k, v in vecs.items()}
    res = {"mode": "encoder", "samples": args.samples, "seed": args.seed, "frameskip": args.frameskip,
           "data": args.data, "encoders": dict(paths),
           "curves": {k: v[: args.components].tolist() for k, v in curves.items()},
           "components_for": {k: {str(l): components_for(v, l) for l in LEVELS} for k, v in curves.items()},
           "vectors": {k: int(len(v)) for k, v in vecs.items()}, "dim": {k: int(v.shape[1]) for k, v in vecs.items()}}
    if args.record:
        task = ENV_NAMES.get(TrajectoryDataset(args.data).meta.get("env_id"), "unknown")
        for label, comps in res["components_for"].items():
            append_record(args.record, "bg_pca", {
                "task": task, "encoder": label, "seed": args.record_seed if res["encoders"][label] != "random" else None,
                "vectors": res["vectors"][label], "dim": res["dim"][label],
                "c90": comps["0.9"], "c95": comps["0.95"], "c99": comps["0.99"]})
    return res


def write_tables(out, res: dict, first: str, title: str, footer: str) -> None:
    """``bg_pca.json`` and ``bg_pca.md`` (components for each level, one row per curve) into ``out``; prints it."""
    write_json(out / "bg_pca.json", res)
    rows = [[k, *(v[str(l)] for l in LEVELS)] for k, v in res["components_for"].items()]
    table = markdown_table([first, *(f"components for {int(l * 100)} %" for l in LEVELS)], rows)
    write_text_atomic(out / "bg_pca.md", f"# {title}\n\n{table}\n\n{footer}\n")
    print(table)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ckpt", help="a DDP-WM checkpoint of stage lrm")
    ap.add_argument("--encoder", action="append", default=[],
                    help="label=encoder.pt (repeatable; label=random: untrained, the first checkpoint's shape)")
    ap.add_argument("--frameskip", type=int, default=5, help="--encoder: env steps of one model step")
    ap.add_argument("--record", default=None,
                    help="--encoder: a results file (docs/results/bg_pca.json) to add one record per encoder to")
    ap.add_argument("--record-seed", type=int, default=None, help="--record: the encoders' pretraining seed")
    ap.add_argument("--data", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--samples", type=int, default=200)
    ap.add_argument("--components", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--batch-size", type=int, default=16)
    args = ap.parse_args(argv)
    if bool(args.ckpt) == bool(args.encoder):
        ap.error("give either --ckpt (a DDP-WM checkpoint) or --encoder label=path (one or more)")
    if args.encoder:
        res = encoder_main(args, named_paths(ap, args.encoder, "--encoder"))
        write_tables(run_dir(args.out), res, "encoder", "PCA of background updates of encoders (Appendix A)",
                     f"{args.samples} frame pairs {args.frameskip} env steps apart from {args.data}")
        return res
    gt, pred, meta = updates(args.ckpt, args.data, args.samples, args.seed, args.batch_size)
    if len(gt) < 2:
        raise ValueError(f"only {len(gt)} background update vectors: the localizer flags (almost) every patch")
    curves = {"LRM-predicted updates": explained_variance(pred), "ground-truth updates": explained_variance(gt)}
    res = {"vectors": int(len(gt)), "dim": int(gt.shape[1]), "samples": args.samples, "seed": args.seed,
           "checkpoint": args.ckpt,
           "curves": {k: v[: args.components].tolist() for k, v in curves.items()},
           "components_for": {k: {str(l): components_for(v, l) for l in LEVELS} for k, v in curves.items()}}
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for name, cum in curves.items():
        n = min(args.components, len(cum))
        ax.plot(np.arange(1, n + 1), cum[:n], marker=".", label=name)
    ax.set_xlabel("principal components")
    ax.set_ylabel("cumulative explained variance")
    ax.set_ylim(0, 1.01)
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title(f"Background updates ({len(gt)} vectors of {gt.shape[1]} dims)")
    out = run_dir(args.out)
    save_figure(fig, out / "bg_pca.png")
    plt.close(fig)
    write_tables(out, res, "updates", "PCA of background updates (Appendix A)",
                 f"{res['vectors']} background-patch update vectors from {args.samples} validation windows")
    return res


if __name__ == "__main__":
    main()

"""Mask quality of the high-precision (2x2 sub-patch) localizer vs a patch-level one (paper Table 7).

    python -m ddpwm.analysis.mask_quality --hp outputs/pusht/localizer/checkpoints/last.ckpt \
        --patch outputs/pusht_patchlabels/localizer/checkpoints/last.ckpt --data data/pusht --out runs/mask_quality

Both localizers (any DDP-WM checkpoint of stage localizer or later) run on the same seeded validation windows
(``--samples``, ``--seed``); their changed-patch masks (Eq. 2) are compared with the same ground truth: a
patch changed between the last history frame and the next frame when any of its 2x2 sub-patch pixel labels
is set (``subpatch_change_labels`` with the high-precision checkpoint's label settings). IoU, precision and
recall are accumulated over every patch of every window (torchmetrics). The "patch-level" variant of the paper
is a localizer trained with per-patch labels (``python train.py stage=localizer module.labels.granularity=patch
experiment_name=pusht_patchlabels ...``: the pixel change averaged over the whole patch); which labels each checkpoint was trained with is read from its
``labels`` hyperparameter and printed. Writes ``mask_quality.json`` and ``mask_quality.md`` into ``--out``.
"""

from __future__ import annotations

import argparse

import torch

from ddpwm.analysis.common import markdown_table, run_dir, write_json
from ddpwm.checkpoints import load_ddpwm_checkpoint
from ddpwm.data.windows import validation_windows
from ddpwm.models import subpatch_change_labels
from ddpwm.training.metrics import mask_metrics
from ddpwm.utils.io import write_text_atomic


def evaluate(ckpts: dict[str, str], data: str, samples: int = 400, seed: int = 0, batch_size: int = 32,
             truth_from: str | None = None) -> dict:
    """IoU / precision / recall / F1 of each named localizer checkpoint on the same validation windows.

    The ground truth is the 2x2 sub-patch pixel (or feature) labels with the label mode and threshold of the
    checkpoint named ``truth_from`` (default: the first), whatever granularity each localizer was trained with.
    """
    loaded = {name: load_ddpwm_checkpoint(path, need="localizer") for name, path in ckpts.items()}
    if truth_from is not None and truth_from not in loaded:
        raise ValueError(f"mask_quality: truth_from={truth_from!r} is none of the checkpoints {sorted(loaded)}")
    ref_meta = loaded[truth_from or next(iter(loaded))][1]
    trained = ref_meta.get("labels") or {}
    labels = {"mode": trained.get("mode", "pixel"), "threshold": trained.get("threshold"), "granularity": "subpatch"}
    h = max(int(m["data"]["num_hist"]) for _, m in loaded.values())
    out = {}
    for name, (wm, meta) in loaded.items():
        metrics = mask_metrics("")
        hw = int(meta["data"]["num_hist"])
        changed, truth_changed = [], []
        for win in validation_windows(data, meta, h + 1, samples, seed, batch_size):
            vis, pro, act = win["visual"], win["proprio"], win["action"]
            with torch.no_grad():
                z = wm.encode(vis[:, h - hw : h], pro[:, h - hw : h])
                mask = wm.mask(wm.localize(wm.fuse(wm.tokens(z, act[:, h - hw : h]))))  # (B, N)
            if labels["mode"] == "pixel":
                lab = subpatch_change_labels(vis[:, h - 1], vis[:, h], wm.cfg.grid, "pixel", labels["threshold"],
                                             image_size=int(meta["data"]["image_size"]))
            else:
                with torch.no_grad():
                    tok = wm.encoder(vis[:, h - 1 : h + 1].flatten(0, 1)).view(vis.shape[0], 2, *z["visual"].shape[2:])
                lab = subpatch_change_labels(tok[:, 0], tok[:, 1], wm.cfg.grid, "feature", labels["threshold"])
            truth = lab.amax(-1) > 0  # (B, N)
            metrics.update(mask.flatten().long(), truth.flatten().long())
            changed.append(mask.sum(1).float())
            truth_changed.append(truth.sum(1).float())
        res = {k: float(v) for k, v in metrics.compute().items()}
        res.update(
            checkpoint=meta["path"], stage=meta["stage"], trained_labels=meta.get("labels"),
            mean_changed=float(torch.cat(changed).mean()), mean_true_changed=float(torch.cat(truth_changed).mean()),
        )
        out[name] = res
    return {"ground_truth_labels": labels, "samples": samples, "seed": seed, "results": out}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--hp", required=True, help="checkpoint of the high-precision (2x2 sub-patch) localizer")
    ap.add_argument("--patch", required=True, help="checkpoint of the patch-level localizer")
    ap.add_argument("--data", required=True, help="dataset folder (its validation split is used)")
    ap.add_argument("--out", required=True, help="run folder")
    ap.add_argument("--samples", type=int, default=400)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--batch-size", type=int, default=32)
    args = ap.parse_args(argv)
    res = evaluate({"Patch-level": args.patch, "High-Precision": args.hp}, args.data, args.samples, args.seed,
                   args.batch_size, truth_from="High-Precision")
    out = run_dir(args.out)
    rows = [[n, r["mask_iou"], r["mask_precision"], r["mask_recall"], r["mean_changed"], r["mean_true_changed"]]
            for n, r in res["results"].items()]
    table = markdown_table(["localizer", "IoU", "precision", "recall", "mean flagged", "mean true changed"], rows)
    write_json(out / "mask_quality.json", res)
    write_text_atomic(out / "mask_quality.md", f"# Mask quality (Table 7)\n\n{table}\n\nground truth: "
                      f"{res['ground_truth_labels']}, {args.samples} validation windows, seed {args.seed}\n")
    print(table)
    return res


if __name__ == "__main__":
    main()

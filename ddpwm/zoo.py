"""The model zoo: trained checkpoints as small, weights-only folders that plan on a fresh clone.

    python -m ddpwm.zoo export outputs/pusht_cpu/lrm --name pusht/ddpwm      # a stage folder (its best) or a .ckpt
    python -m ddpwm.zoo export outputs/pusht_cpu/dense/checkpoints/last.ckpt --name pusht/dense --dtype float32
    python -m ddpwm.zoo check zoo/pusht/ddpwm                                 # load it as plan.py does
    python plan.py ckpt=zoo/pusht/ddpwm env.kwargs.image_size=64 dataset=...  # plan with it

An entry ``<root>/<task>/<name>/`` (``zoo/README.md``) holds

    model.ckpt     a stage checkpoint of weights only: the plannable model's ``state_dict`` (``model.*``, float16 or
                   float32) and the ``hyper_parameters`` that rebuild it, with ``zoo`` (format, dtype, source) added;
                   no optimizer state, no loops; read with ``weights_only=True`` (``ddpwm.checkpoints``)
    encoder.pt     the frozen self-supervised encoder's file, byte for byte (its ``cache_key`` is the file's sha256),
                   named relatively in ``hyper_parameters.encoder.ckpt``; a DINOv2 encoder is referenced by its
                   ``weights`` setting (hub id or path) and not copied, a seeded random one needs nothing
    config.yaml    the training run's composed config (the stage folder's ``config.yaml``), when it exists
    metrics.json   the training outcome (``finished.json``: stopping epoch, best checkpoint and score; the
                   validation metrics its CSV log has for the exported checkpoint's epoch), the export's float16
                   check and every file's size and sha256

Float16: the weights are rounded to float16 on disk and computed in float32 after loading. ``--dtype auto`` (the
default) keeps float16 only when it is lossless for planning: on ``PROBES`` start states of the task (the
evaluation's own seeded instances) the costs of ``SAMPLES`` random action sequences of the planning horizon, under
the float32 and the float16 weights, pick the same elite set (CEM's top ``ELITES``) and the same best sequence;
otherwise float32. ``--dtype float16`` / ``float32`` decide by hand (the check is reported either way).

An entry is written into a hidden temp folder beside its target, loaded back as plan.py loads it, and renamed into
place only when it is complete and under ``--max-mb`` (5 MB, decimal): a bigger one is refused and nothing is left.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ddpwm import checkpoints as ck
from ddpwm.utils.io import file_sha256, write_json_atomic

ZOO_FORMAT = 1
MAX_MB = 5.0  # decimal megabytes per entry, all files together
ENCODER_FILE = "encoder.pt"
PROBES, SAMPLES, ELITES, HORIZON = 4, 64, 8, 5  # the float16 check


class ZooError(ValueError):
    """An export that cannot be made (too big, an encoder that cannot be found, a name in use)."""


def source_checkpoint(path: str | Path) -> Path:
    """The checkpoint a path names: a file, a zoo entry, or a stage run folder (its best checkpoint)."""
    path = Path(path)
    if path.is_dir() and not (path / ck.ZOO_MODEL_FILE).is_file():
        return ck.best_checkpoint(path / ck.CHECKPOINT_DIR if (path / ck.CHECKPOINT_DIR).is_dir() else path)
    return ck.checkpoint_file(path)


def _round_fp16(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v.half() if v.is_floating_point() else v for k, v in state.items()}


@torch.no_grad()
def fp16_check(model: torch.nn.Module, meta: dict[str, Any], seed: int = 99) -> dict[str, Any]:
    """Whether float16-rounded weights plan like the float32 ones (see the module docstring): ``{"lossless",
    "elites_same", "best_same", "min_elite_overlap" (the smallest share of a probe's elites both pick),
    "max_cost_diff", "max_rel_cost_diff" (over the spread of a probe's costs; large when the costs hardly differ),
    "probes", "samples", "elites", "horizon", "seed"}``. ``model`` must have its encoder attached (it is left unchanged)."""
    import copy

    from ddpwm.planning.instances import make_env, sample_instance
    from ddpwm.planning.normalize import Normalizer
    from ddpwm.planning.rollout import rollout_cost

    data = meta["data"]
    env = make_env(data["env_id"], {"image_size": int(data["image_size"])})
    norm = Normalizer.from_stats(meta["stats"])
    starts, goals = [], []
    for i in range(PROBES):
        inst = sample_instance(env, i, seed)
        obs, _ = env.reset(seed=inst.seed, options={"state": inst.start_state})
        starts.append((obs["visual"], obs["proprio"]))
        goals.append((inst.goal_visual, inst.goal_proprio))

    def encode(m, frames):
        vis = torch.as_tensor(np.stack([f[0] for f in frames])).permute(0, 3, 1, 2)[:, None]  # (P, 1, 3, S, S)
        pro = torch.as_tensor(norm.proprio(np.stack([f[1] for f in frames])))[:, None]  # (P, 1, P)
        return m.encode(vis, pro.float())

    half = copy.deepcopy(model)
    half.load_state_dict({k: v.float() if v.is_floating_point() else v
                          for k, v in _round_fp16(model.state_dict()).items()})
    actions = torch.randn(PROBES, SAMPLES, HORIZON, model.action_dim, generator=torch.Generator().manual_seed(seed))
    costs = []
    for m in (model, half):
        torch.manual_seed(seed)  # sparse models draw their static padding from the global RNG
        costs.append(rollout_cost(m, encode(m, starts), encode(m, goals), None, 1.0)(actions))  # (P, S)
    full, rounded = costs
    overlap = [len(set(full[p].topk(ELITES, largest=False).indices.tolist())
                   & set(rounded[p].topk(ELITES, largest=False).indices.tolist())) / ELITES for p in range(PROBES)]
    elites_same = min(overlap) == 1.0
    best_same = bool((full.argmin(1) == rounded.argmin(1)).all())
    diff = (full - rounded).abs()
    spread = full.std(1, keepdim=True).clamp_min(1e-12)
    return {"lossless": bool(elites_same and best_same), "elites_same": bool(elites_same), "best_same": best_same,
            "min_elite_overlap": min(overlap),
            "max_cost_diff": float(diff.max()), "max_rel_cost_diff": float((diff / spread).max()),
            "probes": PROBES, "samples": SAMPLES, "elites": ELITES, "horizon": HORIZON, "seed": seed}


def _training_outcome(run_dir: Path, epoch: int | None = None) -> dict[str, Any]:
    """finished.json and the validation metrics of the CSV log of a stage run folder (what exists): those of the
    exported checkpoint's ``epoch`` (e.g. the best one, earlier than the log's end), else the log's last."""
    out: dict[str, Any] = {}
    finished = run_dir / "finished.json"
    if finished.is_file():
        out["finished"] = json.loads(finished.read_text())
    log = run_dir / "csv" / "metrics.csv"
    if log.is_file():
        with open(log) as f:
            rows = [r for r in csv.DictReader(f) if any(k.startswith("val/") and v for k, v in r.items())]
        # a resumed run may log an epoch twice: its last row counts
        same = [r for r in rows if epoch is not None and r.get("epoch") and float(r["epoch"]) == epoch]
        if rows:
            row = (same or rows)[-1]
            out["validation"] = {k: float(v) for k, v in row.items() if v and (k.startswith("val/") or k == "epoch")}
    return out


def _encoder_file(meta: dict[str, Any]) -> Path | None:
    """The encoder file an entry must hold (self-supervised kinds), None when it is referenced or seeded."""
    enc = meta["encoder"]
    if enc.get("kind") in ("ssl", "pretrained"):
        path = Path(str(enc.get("ckpt") or ""))
        if not path.is_file():
            raise ZooError(f"the checkpoint's encoder file {path} (encoder.ckpt) is not here: export on the machine "
                           f"that trained it, or copy the encoder.pt there first")
        return path
    return None


def export(ckpt: str | Path, name: str, root: str | Path = "zoo", dtype: str = "auto", max_mb: float = MAX_MB,
           force: bool = False) -> Path:
    """Write the zoo entry ``<root>/<name>`` from the stage checkpoint ``ckpt`` (see the module docstring);
    ``name`` without a ``/`` is put under the checkpoint's task. Returns the entry folder."""
    if dtype not in ("auto", "float16", "float32"):
        raise ZooError(f"dtype must be auto, float16 or float32, got {dtype!r}")
    src = source_checkpoint(ckpt)
    model, meta = ck.load_world_model(src)
    task = Path(meta["data"]["env_id"]).name.split("-")[0].lower()
    target = Path(root) / (name if "/" in name else f"{task}/{name}")
    if target.exists() and not force:
        raise ZooError(f"zoo entry {target} exists: choose another name or pass --force to replace it")
    encoder_src = _encoder_file(meta)
    check = fp16_check(model, meta) if dtype != "float32" else None
    use_fp16 = dtype == "float16" or (dtype == "auto" and check["lossless"])
    state = {f"model.{k}": v.detach().cpu().clone() for k, v in model.state_dict().items()}
    hp = {k: v for k, v in meta.items() if k not in ("kind", "path")}
    hp["init_from"] = None  # a path on the training machine
    hp["zoo"] = {"format": ZOO_FORMAT, "dtype": "float16" if use_fp16 else "float32", "kind": meta["kind"],
                 "source": src.name, "source_sha256": file_sha256(src)}
    if encoder_src is not None:
        hp["encoder"] = {**hp["encoder"], "ckpt": ENCODER_FILE}
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.tmp-"))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes it private (0700); the entry is a folder like any other
    try:
        torch.save({"state_dict": _round_fp16(state) if use_fp16 else state, "hyper_parameters": hp},
                   tmp / ck.ZOO_MODEL_FILE)
        if encoder_src is not None:
            shutil.copyfile(encoder_src, tmp / ENCODER_FILE)
        config = src.parent.parent / "config.yaml"
        if src.parent.name == ck.CHECKPOINT_DIR and config.is_file():
            shutil.copyfile(config, tmp / "config.yaml")
        files = {p.name: {"bytes": p.stat().st_size, "sha256": file_sha256(p)} for p in sorted(tmp.iterdir())}
        size = sum(f["bytes"] for f in files.values()) / 1e6
        if size > max_mb:
            parts = ", ".join(f"{n} {f['bytes'] / 1e6:.2f} MB" for n, f in files.items())
            hint = ""
            if not use_fp16:
                hint = " (float16 weights would about halve model.ckpt: --dtype float16"
                if check is not None:
                    hint += (f"; the float16 check found elite overlap {check['min_elite_overlap']:.3f}, cost "
                             f"differences up to {check['max_rel_cost_diff']:.3g} of their spread")
                hint += ")"
            raise ZooError(f"zoo entry {target} would be {size:.2f} MB ({parts}), over the {max_mb:g} MB limit{hint}; "
                           f"export a smaller model")
        loaded, _ = ck.load_world_model(tmp)  # as plan.py will load it: weights_only, encoder rebuilt and checked
        if loaded.kind != model.kind:
            raise ZooError(f"the entry loads as {loaded.kind!r}, the checkpoint is {model.kind!r}")
        training = {}
        if src.parent.name == ck.CHECKPOINT_DIR:  # a stage run's checkpoint: Lightning's epoch it was saved in
            training = _training_outcome(src.parent.parent, ck.read_checkpoint(src).get("epoch"))
        metrics = {"training": training,
                   "export": {"dtype": hp["zoo"]["dtype"], "requested": dtype, "fp16_check": check,
                              "size_mb": round(size, 4), "max_mb": max_mb},
                   "files": files}
        write_json_atomic(tmp / "metrics.json", metrics)
        for p in tmp.iterdir():
            with open(p, "rb") as f:
                os.fsync(f.fileno())
        if target.exists():  # --force: the old entry out of the way first, removed once the new one is in place
            old = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.old-"))
            os.replace(target, old / target.name)
            os.replace(tmp, target)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return target


def check_entry(entry: str | Path) -> dict[str, Any]:
    """Load a zoo entry as plan.py does and verify its files against metrics.json -> a summary dict."""
    entry = Path(entry)
    model, meta = ck.load_world_model(entry)
    recorded = json.loads((entry / "metrics.json").read_text())["files"]
    bad = [n for n, f in recorded.items() if n != "metrics.json" and file_sha256(entry / n) != f["sha256"]]
    if bad:
        raise ZooError(f"zoo entry {entry}: {bad} differ from the sha256 in metrics.json")
    return {"entry": str(entry), "kind": model.kind, "env_id": meta["data"]["env_id"], "dtype": meta["zoo"]["dtype"],
            "encoder": meta["encoder"].get("name"),
            "size_mb": round(sum(p.stat().st_size for p in entry.iterdir()) / 1e6, 4)}


def main(argv: list[str] | None = None) -> Any:
    p = argparse.ArgumentParser(prog="python -m ddpwm.zoo", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("export", help="write a zoo entry from a stage checkpoint (or a stage run folder's best)")
    e.add_argument("ckpt", help="a .ckpt of stage lrm / primary / dense, or a stage run folder")
    e.add_argument("--name", required=True, help="entry name under --root, e.g. pusht/ddpwm (task added if no '/')")
    e.add_argument("--root", default="zoo")
    e.add_argument("--dtype", default="auto", choices=["auto", "float16", "float32"])
    e.add_argument("--max-mb", type=float, default=MAX_MB)
    e.add_argument("--force", action="store_true", help="replace an existing entry of that name")
    c = sub.add_parser("check", help="load entries as plan.py does and verify their files")
    c.add_argument("entries", nargs="+")
    args = p.parse_args(argv)
    if args.cmd == "export":
        try:
            entry = export(args.ckpt, args.name, args.root, args.dtype, args.max_mb, args.force)
        except ZooError as err:
            raise SystemExit(f"python -m ddpwm.zoo export: {err}") from None
        print(json.dumps({"entry": str(entry), **json.loads((entry / "metrics.json").read_text())["export"]}))
        return entry
    out = [check_entry(x) for x in args.entries]
    for row in out:
        print(json.dumps(row))
    return out


if __name__ == "__main__":
    main()

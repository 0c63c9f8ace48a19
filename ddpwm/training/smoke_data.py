"""A tiny dataset for runs without one (``debug=smoke``): a few short episodes of a task, made once and reused.

It is collected with ``ddpwm.data.collect`` (the task's own data policy, per-episode seeds) into a folder named
by its settings under ``smoke_data.root``; collection goes to a temporary folder renamed into place, so a killed
run or a concurrent one (DDP ranks) never leaves a half-written dataset behind. ``collect`` writes its
``manifest.json``; a smoke dataset made before manifests existed gets one once its shards check out in full, and
one that fails the check is moved aside (``<name>.corrupt``) and collected again.
"""

from __future__ import annotations

import logging
import shutil
import tempfile
from pathlib import Path

from omegaconf import DictConfig

from ddpwm.data import manifest as mf
from ddpwm.data.collect import collect
from ddpwm.data.files import move_aside
from ddpwm.data.format import DatasetFormatError
from ddpwm.utils.config import to_plain

log = logging.getLogger(__name__)


def smoke_dataset_dir(spec: dict) -> Path:
    """The folder of the dataset described by ``spec`` (env, env_kwargs, episodes, episode_length, seed, root)."""
    kw = "-".join(f"{k}{v}" for k, v in sorted((spec.get("env_kwargs") or {}).items()))
    name = f"{spec['env']}-{spec['episodes']}x{spec['episode_length']}-seed{spec['seed']}" + (f"-{kw}" if kw else "")
    return Path(spec["root"]) / name


def ensure_smoke_dataset(cfg: DictConfig) -> Path:
    """``cfg.smoke_data``'s dataset folder, collected first if it does not exist yet."""
    if not cfg.get("smoke_data"):
        raise ValueError("data.data_dir is null and no smoke_data is configured: give data.data_dir=DATASET_FOLDER "
                         "(python -m ddpwm.data.collect ... writes one) or use debug=smoke")
    spec = to_plain(cfg.smoke_data)
    out = smoke_dataset_dir(spec)
    if any(out.glob("*.mcap")) and _has_manifest(out):
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.tmp-"))
    log.info("Collecting the smoke dataset %s", out)
    try:
        collect(env=spec["env"], episodes=int(spec["episodes"]), output_dir=tmp,
                episode_length=int(spec["episode_length"]), env_kwargs=spec.get("env_kwargs") or {},
                shard_size=int(spec["episodes"]), workers=0, seed=int(spec["seed"]), progress=False)
        try:
            tmp.rename(out)
        except OSError:  # another process finished first: keep its copy
            if not any(out.glob("*.mcap")):
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return out


def _has_manifest(out: Path) -> bool:
    """Give a smoke dataset of an older ddpwm its manifest; False (after moving it aside) if it fails the check."""
    if (out / mf.MANIFEST_NAME).exists():
        return True
    try:
        mf.write_manifest(out, mf.build_manifest(out))
        return True
    except DatasetFormatError as e:
        log.warning("the smoke dataset %s is damaged (%s); moved it aside to %s, collecting it again", out, e,
                    move_aside(out).name)
        return False
    except OSError as e:  # a read-only root: use it as it is (it opens with a warning about the manifest)
        log.info("could not add a manifest to the smoke dataset %s (%s)", out, e)
        return True

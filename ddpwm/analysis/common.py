"""What the paper's analyses share besides the library: run folders, JSON, figures and Markdown tables.

Their checkpoints are read with :mod:`ddpwm.checkpoints` (``load_world_model``, ``load_ddpwm_checkpoint``) and
their seeded validation windows with ``ddpwm.data.windows.validation_windows`` (the validation episodes chosen as
the DataModule chooses them, ``val_fraction`` / ``split_seed`` of ``ddpwm/conf/data/default.yaml``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from ddpwm.utils.io import atomic_path, write_text_atomic
from ddpwm.utils.results import markdown_table as _markdown_table


def named_paths(ap: argparse.ArgumentParser, items: list[str], flag: str = "--ckpt") -> dict[str, str]:
    """``["NAME=PATH", ...]`` of a repeated command-line option -> ``{NAME: PATH}`` in the given order
    (``ap.error`` for an item without both parts or a name given twice)."""
    out = {}
    for item in items:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            ap.error(f"{flag} expects NAME=PATH, got {item!r}")
        if name in out:
            ap.error(f"{flag} {name!r} given twice")
        out[name] = path
    return out


def same_task(metas: dict[str, dict[str, Any]], paths: dict[str, str]) -> dict[str, Any]:
    """The first of the named checkpoints' hyperparameters, after checking that every other one is of the same
    env and frameskip (their windows are drawn once, for all): ``ValueError`` naming the odd one otherwise."""
    ref = next(iter(metas.values()))
    for name, meta in metas.items():
        if meta["data"]["env_id"] != ref["data"]["env_id"] or meta["data"]["frameskip"] != ref["data"]["frameskip"]:
            raise ValueError(f"checkpoint {name} ({paths[name]}) is of {meta['data']['env_id']} / frameskip "
                             f"{meta['data']['frameskip']}, the first of {ref['data']['env_id']} / "
                             f"{ref['data']['frameskip']}")
    return ref


def run_dir(path: str | Path) -> Path:
    """The analysis' output folder, created."""
    p = Path(path)
    p.mkdir(parents=True, exist_ok=True)
    return p


def write_json(path: str | Path, obj: Any) -> None:
    """Write ``obj`` as indented JSON atomically (numpy scalars as floats)."""
    write_text_atomic(path, json.dumps(obj, indent=2, default=float))


def save_figure(fig, path: str | Path) -> Path:
    """Save a matplotlib figure as PNG atomically (``ddpwm.utils.io.atomic_path``); returns ``path``."""
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120, bbox_inches="tight")
    return path


def markdown_table(header: list[str], rows: list[list[Any]]) -> str:
    """The analyses' tables: ``ddpwm.utils.results.markdown_table`` with 4 significant digits."""
    return _markdown_table(header, rows, float_format=".4g", none="None")

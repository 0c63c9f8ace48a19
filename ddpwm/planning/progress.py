"""The resumable record of a closed-loop evaluation: ``progress.json`` in its run folder.

A 50-episode Push-T evaluation with the paper's CEM 300 x 30 runs for hours on a CPU. ``MPCEvaluator.run`` with
an ``out_dir`` writes this file atomically each time an episode ends: the finished episodes, every decision's
time, the state of the caller's meters (``ddpwm.planning.sparsity.SparsityMeter``) and the *key* of the run (the
evaluation's settings and what the caller adds: the checkpoint and its sha256, the goal dataset, the cost). Run
again into the same folder with the same key, it plans only the episodes that have no record yet; with another
key it refuses, naming the settings that differ, rather than mixing two evaluations in one result.

Each episode has its own seeded instance and CEM generator, so an episode's outcome does not depend on which
others it was planned beside (``tests/planning/test_mpc.py``): a resumed run gives the episodes an uninterrupted
one would, up to the float rounding of differently sized batched rollouts. Episodes that were under way when the
process stopped are planned again from their start. The meters' counts keep the decisions made before the stop
up to the last finished episode, so ``k`` is the mean over every decision this run's models made.

``python -m ddpwm.planning.status RUN`` says how far a run folder is.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch

from ddpwm.utils.io import write_text_atomic

FILE_NAME = "progress.json"
FORMAT = "ddpwm-mpc-progress"
VERSION = 1
#: settings left out of the key: more episodes may continue a run of fewer (episode n is the same instance)
NOT_KEYED = ("episodes",)


def to_json(o: Any) -> Any:
    """``json.dumps`` default of the evaluation's files: numpy scalars and arrays, tensors and paths."""
    if isinstance(o, (np.integer, np.floating, np.bool_)):
        return o.item()
    if isinstance(o, (np.ndarray, torch.Tensor)):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def run_key(settings: Mapping[str, Any], extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The key a progress file must match: the evaluation's settings (but ``NOT_KEYED``) and ``extra``, as JSON
    would give them back (tuples as lists, numpy numbers as numbers)."""
    key = {"settings": {k: v for k, v in settings.items() if k not in NOT_KEYED}, **dict(extra or {})}
    return json.loads(json.dumps(key, default=to_json))


def upgrade_key(stored: Mapping[str, Any], current: Mapping[str, Any]) -> dict[str, Any]:
    """``stored`` with the settings that a file written before they existed lacks, set to what that version did:
    white CEM noise (``noise_beta`` 0, under which ``noise_substeps`` does nothing, so it takes the current value)
    and the proprio term over every component (``proprio_dims`` None). A run with other values still differs."""
    key = json.loads(json.dumps(stored))
    settings, now = key.get("settings"), current.get("settings")
    if not isinstance(settings, dict) or not isinstance(now, Mapping):
        return key
    planner, now_planner = settings.get("planner"), now.get("planner")
    if (isinstance(planner, dict) and isinstance(now_planner, Mapping) and planner.get("type") == "CEMPlanner"
            and "noise_beta" not in planner):
        planner["noise_beta"] = 0.0
        if "noise_substeps" in now_planner:
            planner.setdefault("noise_substeps", now_planner["noise_substeps"])
    if "proprio_space" in settings and "proprio_dims" in now:
        settings.setdefault("proprio_dims", None)
    return key


def _start_over(path: Path) -> str:
    return f"delete {path} (or pass resume=false) to start this evaluation over"


class Progress:
    """The finished episodes of one run folder and the file that keeps them (see the module docstring)."""

    def __init__(self, out_dir: str | Path, key: Mapping[str, Any]) -> None:
        self.path = Path(out_dir) / FILE_NAME
        self.key = dict(key)
        self.episodes: list[dict[str, Any]] = []
        self.decision_times: list[dict[str, float]] = []
        self.meters: dict[str, Any] = {}

    @classmethod
    def read(cls, out_dir: str | Path) -> "Progress | None":
        """The progress stored in ``out_dir`` under the key it was written with; None without a file. A file that
        is not one is refused, naming it."""
        path = Path(out_dir) / FILE_NAME
        if not path.is_file():
            return None
        hint = _start_over(path)
        try:
            data = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ValueError(f"{path} is not a readable evaluation progress file ({e}); {hint}") from e
        if not isinstance(data, dict) or data.get("format") != FORMAT or data.get("version") != VERSION:
            got = (data.get("format"), data.get("version")) if isinstance(data, dict) else type(data).__name__
            raise ValueError(f"{path}: format {got!r}, expected ({FORMAT!r}, {VERSION}); {hint}")
        prog = cls(out_dir, data["key"])
        prog.episodes, prog.decision_times = list(data["episodes"]), list(data["decision_times"])
        prog.meters = dict(data.get("meters") or {})
        return prog

    @classmethod
    def open(cls, out_dir: str | Path, key: Mapping[str, Any], resume: bool = True) -> "Progress":
        """The progress of ``out_dir``: the stored one when ``resume`` and its file exists (refused when its key
        differs from ``key`` or the file is not one), else an empty one that will replace the file."""
        stored = cls.read(out_dir) if resume else None
        if stored is None:
            return cls(out_dir, key)
        stored.key = upgrade_key(stored.key, key)
        if stored.key != dict(key):
            from ddpwm.checkpoints import differing_settings

            diff = differing_settings(stored.key, dict(key), found_name="progress.json")
            raise ValueError(f"{stored.path} holds episodes of another evaluation: {'; '.join(diff)}. Plan into "
                             f"another folder, or {_start_over(stored.path)}")
        return stored

    def save(self, episodes: Sequence[Mapping[str, Any]], decision_times: Sequence[Mapping[str, float]],
             meters: Mapping[str, Any]) -> None:
        """Replace the file (atomically) with these finished episodes, decision times and meter states."""
        self.episodes, self.decision_times, self.meters = list(episodes), list(decision_times), dict(meters)
        payload = {"format": FORMAT, "version": VERSION, "key": self.key, "episodes": self.episodes,
                   "decision_times": self.decision_times, "meters": self.meters}
        write_text_atomic(self.path, json.dumps(payload, default=to_json) + "\n")

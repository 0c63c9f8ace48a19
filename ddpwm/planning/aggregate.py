"""Data aggregation: a dataset of the offline data plus the episodes a planner executed with a world model.

``python -m ddpwm.planning.aggregate --base DATA --runs RUN [RUN ...] --out NEW`` writes a new dataset folder
that holds every episode of ``DATA`` (indices kept) followed by one episode per planning episode of each run (a
``plan.py`` output folder or its ``results.json``). Those are replayed in the env, not read from the run: each
run's ``results.json`` names its goal dataset and evaluation settings, from which the episode's start state is
drawn again (:func:`ddpwm.planning.instances.sample_instance`, the evaluator's own draw), and its executed env
actions are stepped from there while every frame is recorded (:func:`ddpwm.data.collect.record_episode`, the
loop that collects the offline data). A replay that does not end where the run recorded (its final distance to
the goal) is refused: the env, the goal dataset or the settings differ from the run's.

Why: a planner scores thousands of action sequences with the model, and the data policy's episodes cover few of
them. The search finds the sequences the model predicts wrongly in its favour and executes them; with the
resulting frames in the training data the model learns what those actions really do (the DAgger / model-based
RL data loop; DINO-WM trains offline only). Its planning episodes for this should come from goals of the
*training* data (``plan.py dataset=<the training data>``), so the held-out goals stay held out. A few hundred
planning episodes are a small share of the windows of a thousand offline ones; ``--copies N`` writes each of them
N times, so an epoch samples them N times as often.

The new folder's ``ddpwm.dataset`` record is the base's with ``policy`` naming both sources and ``source``
``ddpwm.planning.aggregate``; ``aggregate.json`` beside the shards lists which episode indices came from which run
(checkpoint, goal dataset, planner settings); it is written first, so an interrupted aggregation's folder is
known as one. Shards are written atomically; a rerun rewrites an earlier aggregation's folder from scratch (the
manifest's ``episodes`` equals its ``planned_episodes`` once it is complete), and any other existing folder is
refused as ``--out``.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from ddpwm.data import format as fmt
from ddpwm.data import manifest as mf
from ddpwm.data.collect import record_episode, shard_path
from ddpwm.data.reader import TrajectoryDataset
from ddpwm.data.writer import ShardWriter
from ddpwm.utils.io import atomic_write
from ddpwm.utils.results import read_results, results_file

#: a replay must end this close to the run's recorded final distance (the env's units): float32 actions against
#: the run's float64 ones move a contact simulation by far less
FINAL_TOLERANCE = 1e-2
SOURCE = "ddpwm.planning.aggregate"


def read_run(run: str | Path) -> dict[str, Any]:
    """A planning run's ``results.json`` (``run`` is the file or its folder), checked for what a replay needs."""
    path = results_file(run)
    try:
        results = read_results(path)
    except (OSError, ValueError) as e:
        raise ValueError(f"--runs {run}: cannot read a planning results.json there ({e})") from None
    settings = results.get("settings") or {}
    missing = [k for k in ("env_id", "env_kwargs", "seed", "goal_steps", "redraw_solved") if k not in settings]
    if missing or "episodes_detail" not in results:
        raise ValueError(f"{path}: not a plan.py results.json with its settings and episodes (missing "
                         f"{missing or ['episodes_detail']})")
    for ep in results["episodes_detail"]:
        if not ep.get("actions"):
            raise ValueError(f"{path}: episode {ep.get('index')} has no executed actions to replay")
    results["_path"] = str(path)
    return results


def replayed_episodes(results: dict[str, Any]) -> Iterator[fmt.Episode]:
    """The run's planning episodes replayed in its env (numbered as the run's; the caller renumbers them), each
    checked against the final distance the run recorded (``final.state_dist``, else ``final.chamfer``)."""
    from ddpwm.planning.instances import make_env, sample_instance

    s = results["settings"]
    goal_data = results.get("goal_dataset")
    dataset = TrajectoryDataset(goal_data) if goal_data and s.get("goal_steps") else None
    env = make_env(s["env_id"], s["env_kwargs"])
    try:
        for ep in results["episodes_detail"]:
            inst = sample_instance(env, int(ep["index"]), int(s["seed"]), dataset, s.get("goal_steps"),
                                   bool(s["redraw_solved"]))
            actions = np.asarray(ep["actions"], np.float32)  # (T, A): the executed, clipped env actions
            steps = iter(actions)
            out = record_episode(env, int(ep["index"]), inst.seed, len(actions),
                                 lambda steps=steps: lambda obs: next(steps), start_state=inst.start_state)
            check_final(results["_path"], ep, env.eval_state(inst.goal_state, env.get_state()))
            yield out
    finally:
        env.close()


def check_final(where: str, ep: dict[str, Any], final: dict[str, Any]) -> None:
    """Refuse a replay that does not reproduce the run's recorded final distance to the goal."""
    recorded = ep.get("final") or {}
    key = next((k for k in ("state_dist", "chamfer") if k in recorded and k in final), None)
    if key is None:
        raise ValueError(f"{where}: episode {ep.get('index')} records no final state_dist or chamfer to check its "
                         f"replay against (has {sorted(recorded)})")
    if abs(float(final[key]) - float(recorded[key])) > FINAL_TOLERANCE * max(1.0, abs(float(recorded[key]))):
        raise ValueError(f"{where}: episode {ep['index']} replayed to {key} {final[key]:.4f}, the run recorded "
                         f"{recorded[key]:.4f}: the env, its goal dataset or the evaluation settings differ from "
                         f"the run's")


def aggregate(base: str | Path, runs: Sequence[str | Path], out: str | Path, shard_size: int = 50,
              copies: int = 1, progress: bool = True) -> Path:
    """Write ``out`` = ``base``'s episodes + the runs' replayed planning episodes (module docstring), each planning
    episode ``copies`` times (consecutive indices; a training epoch then sees it that often); returns ``out``."""
    from tqdm.auto import tqdm

    base, out = Path(base), Path(out)
    if out.resolve() == base.resolve():
        raise ValueError(f"--out {out} is the base dataset: aggregation writes a new folder")
    for name, value in (("shard_size", shard_size), ("copies", copies)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name}={value!r}: must be an integer >= 1")
    src = TrajectoryDataset(base)
    results = [read_run(r) for r in runs]
    for r in results:  # a run's env config also lists the defaults a dataset record leaves out: compare the shared
        ran, kw = r["settings"]["env_kwargs"], src.meta["env_kwargs"]
        if r["settings"]["env_id"] != src.meta["env_id"] or any(ran[k] != kw[k] for k in set(ran) & set(kw)):
            raise ValueError(f"{r['_path']}: planned in {r['settings']['env_id']} {ran}, the base dataset {base} "
                             f"is of {src.meta['env_id']} {kw}")
    meta = {k: v for k, v in src.meta.items() if k != fmt.CHECKSUM_FIELD}
    meta.update(policy=f"{src.meta['policy']} + MPC episodes", source=SOURCE)
    n_base = len(src)
    planned = n_base + copies * sum(len(r["episodes_detail"]) for r in results)
    if out.exists() and any(out.iterdir()):
        if not (out / "aggregate.json").exists():
            raise ValueError(f"--out {out} exists and is not an earlier aggregation's output (no aggregate.json): "
                             "give a new folder")
        shutil.rmtree(out)  # an earlier aggregation's output is rewritten from scratch
    out.mkdir(parents=True, exist_ok=True)
    manifest = mf.new_manifest(meta, planned_episodes=planned)
    provenance = {"base": str(base), "base_episodes": [0, n_base], "copies": copies, "runs": []}
    first = n_base
    for r in results:
        n = copies * len(r["episodes_detail"])
        provenance["runs"].append({"results": r["_path"], "checkpoint": r.get("checkpoint"),
                                   "goal_dataset": r.get("goal_dataset"), "episodes": [first, first + n],
                                   "success_rate": r.get("success_rate"), "settings": r["settings"]})
        first += n
    # written first: a folder left by an interrupted aggregation is then known as one and rewritten by a rerun
    with atomic_write(out / "aggregate.json") as f:
        json.dump(provenance, f, indent=1)

    def episodes() -> Iterator[fmt.Episode]:
        for i in range(n_base):
            ep = src.episode(i)
            ep.index = i
            yield ep
        first = n_base
        for r in results:
            for ep in replayed_episodes(r):
                for _ in range(copies):
                    ep.index = first
                    first += 1
                    yield ep

    bar = tqdm(total=planned, desc=f"aggregating {out.name}", unit="ep", disable=not progress)
    stream = episodes()
    for k in range(math.ceil(planned / shard_size)):
        path = shard_path(out, k)
        with ShardWriter(path, meta) as w:
            indices = []
            for _ in range(min(shard_size, planned - k * shard_size)):
                ep = next(stream)
                w.add_episode(ep)
                indices.append(ep.index)
                bar.update()
            w.close()
            mf.set_shard(manifest, mf.shard_entry(path, indices, w.frames))
        mf.write_manifest(out, manifest)
    bar.close()
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--base", required=True, help="the offline dataset folder")
    p.add_argument("--runs", nargs="+", required=True, help="plan.py output folders (or their results.json)")
    p.add_argument("--out", required=True,
                   help="the new dataset folder (an earlier aggregation's is rewritten, any other refused)")
    p.add_argument("--shard-size", type=int, default=50)
    p.add_argument("--copies", type=int, default=1, help="write each planning episode this many times (oversampling)")
    args = p.parse_args(argv)
    try:
        out = aggregate(args.base, args.runs, args.out, args.shard_size, args.copies)
    except (ValueError, fmt.DatasetFormatError) as e:
        sys.exit(f"aggregate: {e}")
    print(f"wrote {out} ({mf.read_manifest(out)['episodes']} episodes)")


if __name__ == "__main__":
    main()

"""Paired comparison of planning runs on the same instances: is one model's final distance below another's?

    python -m ddpwm.analysis.paired --run nothing=OUT/nothing/results.json --run ddpwm=PLAN/results.json \
        --run dense=PLAN2/results.json --metric chamfer --json OUT/rope_paired.json \
        --record docs/results/paired.json --record-task rope --record-setting cpu112 --record-seed 0

Each run is a ``results.json`` of ``plan.py`` (its ``episodes_detail``) or of ``ddpwm.analysis.oracle_plan``
(``episodes``), or the run folder that holds it. Runs of one evaluation seed plan the same instances (episode n has
seed ``seed * n + 1``), so two runs are compared episode by episode on the episodes they share (matched by seed; a
run may have fewer): the mean paired difference of the final ``--metric`` and its standard error, and how many
episodes each side wins. The first run is the reference every other is compared with, and every pair of the others
is compared too.

A name may stand for several runs of one model on the same instances, e.g. its training seeds
(``--run ddpwm=S0,S1,S2``, paths joined by commas): each episode's metric is then its mean over those runs, so a
pair's standard error is taken over instances (goals), not over runs x goals, whose goals repeat. Such a name
keeps the episodes every one of its runs has.
Where every name is one run whose episodes carry ``success``, the output's ``successes`` pairs them too: the goals
both solve, each alone, and the exact two-sided sign test of the discordant ones (``success_discordance``).
``--record`` appends every pair to the results table ``paired`` (``ddpwm.utils.results``), which the docs render.
"""

from __future__ import annotations

import argparse
import itertools
import math
from typing import Any

from ddpwm.analysis.common import markdown_table, named_paths, write_json
from ddpwm.utils.results import append_record, read_results


def episode_metrics(results: dict[str, Any], metric: str, path: str = "results.json") -> dict[int, float]:
    """``{episode seed: final metric}`` of a plan.py or oracle_plan results file."""
    episodes = results.get("episodes_detail", results.get("episodes"))
    if not isinstance(episodes, list):
        raise ValueError(f"{path}: no per-episode list (expected 'episodes_detail' or 'episodes')")
    out = {}
    for e in episodes:
        if metric not in e.get("final", {}):
            raise ValueError(f"{path}: episode {e.get('index')} has no final {metric!r}; it has "
                             f"{sorted(e.get('final', {}))}")
        out[int(e["seed"])] = float(e["final"][metric])
    return out


def episode_successes(results: dict[str, Any]) -> dict[int, bool] | None:
    """``{episode seed: success}`` of a results file, or None where its episodes carry no success (Rope, Granular)."""
    episodes = results.get("episodes_detail", results.get("episodes")) or []
    if not episodes or not all("success" in e for e in episodes):
        return None
    return {int(e["seed"]): bool(e["success"]) for e in episodes}


def success_discordance(a: dict[int, bool], b: dict[int, bool]) -> dict[str, Any]:
    """On the shared episodes: how many both solve, a only, b only, and the exact two-sided sign test of the
    discordant ones (McNemar's exact test: is b-only as likely as a-only?)."""
    shared = sorted(set(a) & set(b))
    a_only, b_only = sum(a[s] and not b[s] for s in shared), sum(b[s] and not a[s] for s in shared)
    n, k = a_only + b_only, min(a_only, b_only)
    p = min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2**n) if n else 1.0
    return {"episodes": len(shared), "both": sum(a[s] and b[s] for s in shared), "a_only": a_only,
            "b_only": b_only, "sign_test_p": p}


def pooled_metrics(runs: list[dict[int, float]], name: str = "run") -> dict[int, float]:
    """``{episode seed: mean metric over runs}`` on the episodes every run has (one model's runs on the same
    instances, e.g. its training seeds)."""
    shared = set.intersection(*(set(r) for r in runs))
    if not shared:
        raise ValueError(f"{name}: its {len(runs)} runs share no episode (different evaluation seeds?)")
    return {s: sum(r[s] for r in runs) / len(runs) for s in sorted(shared)}


def mean_se(values: list[float]) -> tuple[float, float]:
    """Mean and standard error of the mean (NaN s.e. below two values)."""
    n = len(values)
    mean = sum(values) / n
    if n < 2:
        return mean, float("nan")
    var = sum((v - mean) ** 2 for v in values) / (n - 1)
    return mean, math.sqrt(var / n)


def compare(a: dict[int, float], b: dict[int, float]) -> dict[str, Any]:
    """Paired difference b - a on the shared episodes: mean, s.e., z = mean / s.e., and the episodes each wins."""
    shared = sorted(set(a) & set(b))
    if not shared:
        raise ValueError("the two runs share no episode (different evaluation seeds?)")
    diff = [b[s] - a[s] for s in shared]
    mean, se = mean_se(diff)
    return {"episodes": len(shared), "mean_a": mean_se([a[s] for s in shared])[0],
            "mean_b": mean_se([b[s] for s in shared])[0], "diff": mean, "diff_se": se,
            "z": mean / se if se and se == se else float("nan"),
            "b_lower": sum(d < 0 for d in diff), "b_higher": sum(d > 0 for d in diff)}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(prog="python -m ddpwm.analysis.paired", description=__doc__.split("\n")[0])
    p.add_argument("--run", action="append", required=True, metavar="NAME=PATH",
                   help="a results.json or its run folder, or several joined by commas (their per-episode mean); "
                        "the first is the reference (repeat, at least two)")
    p.add_argument("--metric", default="chamfer", help="the episodes' final metric (chamfer, pos_dist, ...)")
    p.add_argument("--json", default=None, help="write the comparison here (atomically)")
    p.add_argument("--record", default=None, help="append every pair to this results file (table 'paired')")
    p.add_argument("--record-task", default=None, help="the runs' task (with --record)")
    p.add_argument("--record-setting", default=None, help="the runs' evaluation setting, as in planning.json")
    p.add_argument("--record-variant", default=None, help="the models' variant, as in planning.json")
    p.add_argument("--record-seed", type=int, default=None, help="the models' training seed")
    args = p.parse_args(argv)
    if args.record and not (args.record_task and args.record_setting):
        p.error("--record needs --record-task and --record-setting (the rows' names in docs/results/paired.json)")
    results = {name: [(q, read_results(q)) for q in paths.split(",")]
               for name, paths in named_paths(p, args.run, "--run").items()}
    runs = {name: pooled_metrics([episode_metrics(r, args.metric, q) for q, r in rs], name)
            for name, rs in results.items()}  # name -> {episode seed: metric}
    if len(runs) < 2:
        p.error("give at least two --run")
    per_run = {n: dict(zip(("mean", "se"), mean_se(list(v.values())), strict=True), episodes=len(v))
               for n, v in runs.items()}
    pairs = [{"a": a, "b": b, **compare(runs[a], runs[b])} for a, b in itertools.combinations(runs, 2)]
    out = {"metric": args.metric, "runs": per_run, "pairs": pairs}
    wins = {name: episode_successes(rs[0][1]) for name, rs in results.items() if len(rs) == 1}
    if len(wins) == len(runs) and all(w is not None for w in wins.values()):  # one run per name, with successes
        out["successes"] = [{"a": a, "b": b, **success_discordance(wins[a], wins[b])}
                            for a, b in itertools.combinations(runs, 2)]
    print(markdown_table(["run", "episodes", f"mean {args.metric}", "s.e."],
                         [[n, r["episodes"], r["mean"], r["se"]] for n, r in per_run.items()]))
    print()
    print(markdown_table(["b vs a", "shared episodes", "mean b - a", "s.e.", "z", "b lower / higher"],
                         [[f"{q['b']} vs {q['a']}", q["episodes"], q["diff"], q["diff_se"], q["z"],
                           f"{q['b_lower']} / {q['b_higher']}"] for q in pairs]))
    if "successes" in out:
        print()
        print(markdown_table(["b vs a", "both solve", "a only", "b only", "sign test p"],
                             [[f"{q['b']} vs {q['a']}", q["both"], q["a_only"], q["b_only"], q["sign_test_p"]]
                              for q in out["successes"]]))
    if args.json:
        write_json(args.json, out)
    if args.record:
        for q in pairs:
            append_record(args.record, "paired", {
                "task": args.record_task, "setting": args.record_setting, "variant": args.record_variant,
                "seed": args.record_seed, "metric": args.metric, **q})
    return out


if __name__ == "__main__":
    main()

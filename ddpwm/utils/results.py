"""Results as data: records appended to ``docs/results/<name>.json`` by the commands that measure them, and the
docs' tables rendered from those files.

A results file is a JSON list of flat records. ``append_record`` checks a record against its table's fields and
adds it atomically (a record with the same key fields replaces the older one, so a rerun updates its row). A doc
holds a table between ``<!-- results:<name> -->`` and ``<!-- /results:<name> -->``;
``python -m ddpwm.utils.results render DOC`` rewrites every such block from ``<DOC's folder>/results/<name>.json``,
so a figure in the docs is always the one in the data.
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path
from typing import Any, Mapping, Sequence

from ddpwm.utils.io import folder_lock, write_json_atomic, write_text_atomic

#: the tables: field -> allowed types, the fields that identify a row, and the columns shown
TABLES: dict[str, dict[str, Any]] = {
    # closed-loop planning; "setting" names the evaluation protocol (image size, goals, budget, re-planning,
    # planner), defined where the rows are shown (docs/reproduction.md), so rows of one setting compare;
    # "variant" names a change to the model's training or config against the setting's default (null: none),
    # e.g. rollout3 (multi-step fine-tuning), defined beside its measurement
    "planning": {
        "fields": {"task": (str,), "setting": (str,), "model": (str,), "variant": (str, type(None)),
                   "seed": (int, type(None)), "episodes": (int,),
                   "successes": (int, type(None)), "final_distance": (float, int, type(None)),
                   "decision_s": (float, int, type(None)), "k": (float, int, type(None))},
        "key": ("task", "setting", "model", "variant", "seed"),
        "models": ("ddpwm", "dense", "naive_sparse", "nothing", "oracle"),
    },
    # one CEM decision of DDP-WM and of the dense model, timed side by side in one process (python -m
    # ddpwm.bench.planning --record): "setting" the benchmark setting (e.g. pusht-trained: trained checkpoints;
    # dense_trained false: a dense model of the same scale, randomly initialised, timed only),
    # seconds of the full plan (samples x iterations; timed at timed_samples x timed_iterations and rescaled
    # linearly), the medians of the run's repetitions
    "decision_time": {
        "fields": {"task": (str,), "setting": (str,), "dtype": (str,), "ddpwm_trained": (bool,),
                   "dense_trained": (bool,), "episodes": (int,),
                   "samples": (int,), "iterations": (int,), "timed_samples": (int,), "timed_iterations": (int,),
                   "k": (int,),
                   "ddpwm_s": (float,), "dense_s": (float,), "speedup": (float,)},
        "key": ("task", "setting", "dtype"),
    },
    "landscape": {
        "fields": {"task": (str,), "encoder": (str,), "seed": (int, type(None)), "spearman": (float, type(None)),
                   "flat_far": (float, type(None)), "change_share": (float, type(None)),
                   "minutes": (float, int, type(None))},
        "key": ("task", "encoder", "seed"),
    },
    # Appendix A for encoders alone (python -m ddpwm.analysis.bg_pca --encoder ...): principal components that
    # explain 90 / 95 / 99 % of the token updates at the patches whose pixels did not change
    "bg_pca": {
        "fields": {"task": (str,), "encoder": (str,), "seed": (int, type(None)), "vectors": (int,),
                   "c90": (int,), "c95": (int,), "c99": (int,), "dim": (int,)},
        "key": ("task", "encoder", "seed"),
    },
    # two planning runs compared episode by episode (python -m ddpwm.analysis.paired --record): b - a of the
    # final ``metric`` on the ``episodes`` both planned (matched by episode seed), its standard error, z, and the
    # episodes where b ended lower / higher; task, setting and variant name the runs as in "planning"
    "paired": {
        "fields": {"task": (str,), "setting": (str,), "variant": (str, type(None)), "seed": (int, type(None)),
                   "metric": (str,), "a": (str,), "b": (str,), "episodes": (int,),
                   "mean_a": (float,), "mean_b": (float,), "diff": (float,), "diff_se": (float,), "z": (float,),
                   "b_lower": (int,), "b_higher": (int,)},
        "key": ("task", "setting", "variant", "seed", "metric", "a", "b"),
    },
}
_BLOCK = re.compile(r"(<!-- results:(?P<name>[a-z_]+) -->\n)(?P<body>.*?)(<!-- /results:(?P=name) -->)", re.S)


class ResultsError(ValueError):
    """A results file or record that does not follow its table; the message names the file and field."""


def check_record(name: str, record: Mapping[str, Any]) -> dict[str, Any]:
    """``record`` as a plain dict if it has exactly the fields of table ``name`` with their types."""
    if name not in TABLES:
        raise ResultsError(f"unknown results table {name!r}; known: {sorted(TABLES)}")
    spec = TABLES[name]["fields"]
    missing, extra = sorted(set(spec) - set(record)), sorted(set(record) - set(spec))
    if missing or extra:
        raise ResultsError(f"{name} record: missing fields {missing}, unknown fields {extra} (expected {list(spec)})")
    for field, types in spec.items():
        value = record[field]
        if (isinstance(value, bool) and bool not in types) or not isinstance(value, types):
            raise ResultsError(f"{name} record: field {field!r} = {value!r} is a {type(value).__name__}, expected "
                               f"{' or '.join(t.__name__ for t in types)}")
    models = TABLES[name].get("models")
    if models and record["model"] not in models:
        raise ResultsError(f"{name} record: model {record['model']!r} is not one of {list(models)}")
    return dict(record)


def read_records(path: str | Path) -> list[dict[str, Any]]:
    """The records of a results file ([] when it does not exist yet)."""
    path = Path(path)
    if not path.exists():
        return []
    try:
        data = json.loads(path.read_text())
    except ValueError as e:
        raise ResultsError(f"{path}: not valid JSON ({e}); fix or remove it") from None
    if not isinstance(data, list) or not all(isinstance(r, dict) for r in data):
        raise ResultsError(f"{path}: expected a JSON list of records")
    return data


def results_file(path: str | Path) -> Path:
    """A run's ``results.json`` (what ``plan.py`` and ``oracle_plan`` write): ``path`` itself, or the file of that
    name in the folder ``path``."""
    p = Path(path)
    return p / "results.json" if p.is_dir() else p


def read_results(path: str | Path) -> dict[str, Any]:
    """The results a run wrote (``path``: its ``results.json`` or the folder holding one)."""
    p = results_file(path)
    if not p.is_file():
        raise FileNotFoundError(f"{path}: no such results file (expected a results.json or a run folder with one)")
    return json.loads(p.read_text())


def append_record(path: str | Path, name: str, record: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Add ``record`` (checked against table ``name``) to the results file ``path``, atomically; a record with the
    same key fields is replaced. Concurrent writers (plan.py runs finishing together) take turns under a lock on the
    file's folder, so none loses another's record. Returns the file's records."""
    record = check_record(name, record)
    key = TABLES[name]["key"]
    with folder_lock(path):
        records = [r for r in read_records(path) if tuple(r.get(k) for k in key) != tuple(record[k] for k in key)]
        records.append(record)
        records.sort(key=lambda r: tuple(str(r.get(k)) for k in key))
        write_json_atomic(path, records)
    return records


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]], float_format: str = ".3f",
                   none: str = "—") -> str:
    """A GitHub markdown table (no trailing newline); floats formatted with ``float_format``, None as ``none``."""

    def cell(v: Any) -> str:
        if v is None:
            return none
        return format(v, float_format) if isinstance(v, float) else str(v)

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def render_table(name: str, records: Sequence[Mapping[str, Any]]) -> str:
    """The markdown table of table ``name``'s records (every field, in the table's order)."""
    fields = list(TABLES[name]["fields"])
    return markdown_table(fields, [[r.get(f) for f in fields] for r in records]) + "\n"


def seed_summary(records: Sequence[Mapping[str, Any]]) -> str:
    """The "planning" records run with two or more seeds, one row per task, setting, model and
    variant: the per-seed successes (or, for Chamfer tasks, final distances), their mean over seeds ± its standard
    error (the spread between seeds, not the binomial one of an episode count), and the worst seed."""
    groups: dict[tuple, list[Mapping[str, Any]]] = {}
    for r in records:
        if r.get("seed") is not None:
            groups.setdefault(tuple(r.get(k) for k in ("task", "setting", "model", "variant")), []).append(r)
    rows = []
    for (task, setting, model, variant), rs in sorted(groups.items(), key=lambda kv: tuple(map(str, kv[0]))):
        if len(rs) < 2:
            continue
        rs = sorted(rs, key=lambda r: r["seed"])
        chamfer = any(r.get("successes") is None for r in rs)
        vals = [r["final_distance"] if chamfer else r["successes"] / r["episodes"] for r in rs]
        n = len(vals)
        mean = sum(vals) / n
        se = (sum((v - mean) ** 2 for v in vals) / (n - 1) / n) ** 0.5
        per_seed = ", ".join(f"{r['seed']}: " + (f"{r['final_distance']:.3f}" if chamfer else
                                                 f"{r['successes']}/{r['episodes']}") for r in rs)
        worst = max(vals) if chamfer else min(vals)
        rows.append([task, setting, model, variant, n, per_seed, "chamfer" if chamfer else "success rate",
                     f"{mean:.3f} ± {se:.3f}", f"{worst:.3f}"])
    return markdown_table(["task", "setting", "model", "variant", "seeds", "per seed", "metric",
                           "mean ± s.e. over seeds", "worst seed"], rows) + "\n"


#: tables derived from another table's file: name -> (the file's table, the renderer of its records)
VIEWS: dict[str, tuple[str, Any]] = {"planning_seeds": ("planning", seed_summary)}


def render_doc(doc: str | Path) -> list[str]:
    """Rewrite every ``<!-- results:<name> -->`` block of ``doc`` from ``<doc folder>/results/<name>.json``
    (atomically; a view of ``VIEWS`` from its source table's file); returns the names rendered."""
    doc = Path(doc)
    text = doc.read_text()
    names: list[str] = []

    def replace(m: re.Match) -> str:
        name = m.group("name")
        names.append(name)
        source, render = VIEWS.get(name, (name, lambda rs: render_table(name, rs)))
        records = [check_record(source, r) for r in read_records(doc.parent / "results" / f"{source}.json")]
        return m.group(1) + render(records) + m.group(4)

    new = _BLOCK.sub(replace, text)
    if new != text:
        write_text_atomic(doc, new)
    return names


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m ddpwm.utils.results", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("render", help="rewrite the results blocks of docs from docs/results/*.json")
    r.add_argument("docs", nargs="+", type=Path)
    args = p.parse_args(argv)
    for doc in args.docs:
        print(f"{doc}: rendered {render_doc(doc) or 'no results blocks'}")


if __name__ == "__main__":
    main()

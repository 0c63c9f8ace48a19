"""How far resumable evaluations are: one line per run folder from its progress.json (``ddpwm.planning.progress``).

    python -m ddpwm.planning.status RUN [RUN ...]   # episodes planned, successes, hours of decisions, checkpoint
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ddpwm.planning.progress import FILE_NAME


def describe(out_dir: str | Path) -> str:
    """One line on how far the evaluation in ``out_dir`` is (its progress.json, read as stored)."""
    path = Path(out_dir) / FILE_NAME
    if not path.is_file():
        return f"{out_dir}: no {FILE_NAME} (not started, or not a run folder)"
    data = json.loads(path.read_text())
    eps = data.get("episodes") or []
    wins = sum(bool(e.get("success")) for e in eps)
    secs = sum(float(t["seconds"]) for t in data.get("decision_times") or [])
    finished = " (results.json written)" if (Path(out_dir) / "results.json").is_file() else ""
    return (f"{out_dir}: {len(eps)} episodes planned{finished}, {wins} successes, {secs / 3600:.2f} h of decisions;"
            f" checkpoint {data['key'].get('checkpoint', '-')}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m ddpwm.planning.status", description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="+", help="run folders of plan.py (hydra.run.dir) or oracle_plan")
    for run in parser.parse_args(argv).runs:
        print(describe(run))


if __name__ == "__main__":
    main(sys.argv[1:])

"""How far resumable evaluations are: one line per run folder from its progress.json (``ddpwm.planning.progress``).

    python -m ddpwm.planning.status RUN [RUN ...]   # episodes planned, successes, hours of decisions, checkpoint
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ddpwm.planning.progress import FILE_NAME, Progress


def describe(out_dir: str | Path) -> str:
    """One line on how far the evaluation in ``out_dir`` is (its progress.json, read as stored)."""
    prog = Progress.read(out_dir)
    if prog is None:
        return f"{out_dir}: no {FILE_NAME} (not started, or not a run folder)"
    wins = sum(bool(e.get("success")) for e in prog.episodes)
    secs = sum(float(t["seconds"]) for t in prog.decision_times)
    finished = " (results.json written)" if (Path(out_dir) / "results.json").is_file() else ""
    return (f"{out_dir}: {len(prog.episodes)} episodes planned{finished}, {wins} successes, {secs / 3600:.2f} h of "
            f"decisions; checkpoint {prog.key.get('checkpoint', '-')}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m ddpwm.planning.status", description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="+", help="run folders of plan.py (hydra.run.dir) or oracle_plan")
    for run in parser.parse_args(argv).runs:
        print(describe(run))


if __name__ == "__main__":
    main(sys.argv[1:])

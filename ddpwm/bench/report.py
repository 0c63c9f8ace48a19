"""Run the efficiency measurements side by side and write the dated page (``--out``, ``docs/benchmarks.md``).

    python -m ddpwm.bench.report                                   # everything, at the default sizes
    python -m ddpwm.bench.report --throughput-json a.json b.json   # reuse throughput runs already measured
    python -m ddpwm.bench.report --mpc-samples 30 --mpc-iterations 1 --train-steps 3

Measurements (each one a command of its own, called here in one process):
1. FLOPs per forward and sample (``ddpwm.bench.flops``), Push-T and Wall, ours beside the paper's.
2. Single-step throughput (``ddpwm.bench.throughput``), or the raw JSON of earlier throughput runs.
3. MPC decision time, DDP-WM vs dense, at the Push-T planner settings (``ddpwm.bench.planning``).
4. Training samples/s per stage (``ddpwm.bench.training``).
The page lists the machine (``lscpu`` model name, cores, load average before and after: the cores may be
shared), the exact command, and every raw figure. Written atomically to ``--out`` (by default
``docs/benchmarks.md`` of the working directory: run it from the repository root).
"""

from __future__ import annotations

import argparse
import datetime as dt
import importlib
import json
import os
import shlex
import sys
import tempfile
from pathlib import Path
from typing import Any

from ddpwm.bench import flops, throughput
from ddpwm.bench.common import machine
from ddpwm.utils.io import write_text_atomic

#: where the command writes the page by default: the repository's docs/, from the repository root
DEFAULT_OUT = "docs/benchmarks.md"


def optional_bench(module: str, argv: list[str]) -> tuple[Any, str | None]:
    """Run ``module.main(argv + --json tmp)`` if the module exists -> (its JSON, None) or (None, why not)."""
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as e:
        if e.name and module.startswith(e.name):
            return None, f"`{module}` is not present in this checkout"
        raise
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "out.json"
        mod.main([*argv, "--json", str(path)])
        return json.loads(path.read_text()), None


def load_throughput(paths: list[str]) -> dict:
    """Merge the ``runs`` of several ``ddpwm.bench.throughput --json`` files."""
    merged = {"runs": [], "sources": []}
    for p in paths:
        d = json.loads(Path(p).read_text())
        if "runs" not in d:
            raise ValueError(f"{p}: not a ddpwm.bench.throughput JSON (no 'runs')")
        merged["runs"] += [dict(r, source=Path(p).stem) for r in d["runs"]]
        merged["sources"].append({"path": str(p), "machine": d.get("machine"), "reps": d.get("reps")})
        merged.setdefault("machine", d.get("machine"))
    return merged


def mpc_table(data: dict) -> str:
    lines = ["| setting | model | episodes x samples x horizon | iterations measured | measured s | full plan s "
             "(setting) | extrapolated |", "|---|---|---|---|---|---|---|"]
    speed = []
    for r in data["rows"]:
        if "kind" not in r:
            speed.append(f"{r['setting']}: DDP-WM speed-up per decision {r['speedup']:.2f}x")
            continue
        lines.append(f"| {r['setting']} | {r['kind']} | {r['episodes']} x {r['samples']} x {r['horizon']} | "
                     f"{r['iterations']} | {r['measured_s']:.2f} | {r['full_plan_s']:.1f} ({r['full_samples']} x "
                     f"{r['full_iterations']}) | {'yes' if r['full_plan_extrapolated'] else 'no'} |")
    return "\n".join(lines + [""] + speed)


#: the paper's single-step speedups (Table 3, 2080 Ti, batch 128)
PAPER_SPEEDUP = {"pusht": 9.2, "wall": 2.7}


def speedup_summary(tp: dict) -> list[str]:
    out = []
    for r in sorted(tp["runs"], key=lambda r: (r["task"], r["batch"], r["dtype"])):
        v = r["results"].get("ddpwm@k_min")
        if v and "speedup" in v:
            paired = throughput.paired_speedup(r["results"]["dense"]["seconds"], v["seconds"])
            line = (f"{r['task']} batch {r['batch']} {r['dtype']}{' [' + r['source'] + ']' if 'source' in r else ''}: {v['speedup']:.2f}x at k = k_min (ratio of medians), "
                    f"{paired:.2f}x paired")
            if r["task"] in PAPER_SPEEDUP:
                ref = PAPER_SPEEDUP[r["task"]]
                line += f"; the paper: {ref}x"
            out.append(line)
    return out


def render(sections: dict, command: str, info: dict, loads: tuple[float, float], started: str, finished: str) -> str:
    parts = [
        f"# Efficiency benchmarks ({finished[:10]})",
        "",
        f"Measured {started} to {finished} (UTC) with:",
        "",
        f"    {command}",
        "",
        f"Machine: {info['cpu']}, {info['cores']} cores, torch {info['torch']} ({info['torch_threads']} threads), "
        f"Python {info['python']}, GPU: {info['gpu']}. Load average (1 min) {loads[0]:.1f} at the start, "
        f"{loads[1]:.1f} at the end of this command (reused runs were measured earlier, under their own load): "
        "when it exceeds the core count the cores were shared with other jobs and every time below is slower "
        "than on an idle machine (the ratios suffer less; medians are reported).",
        "",
        "Models are the paper-scale configs (`paper_config`) with random weights: the cost does not depend on the "
        "weights, only on the number of patches DDP-WM's localizer flags, which is pinned "
        "(`ddpwm.bench.common.changed_patches`).",
    ]
    for title, body in sections.items():
        parts += ["", f"## {title}", "", body]
    return "\n".join(parts) + "\n"


def main(argv: list[str] | None = None) -> str:
    ap = argparse.ArgumentParser(prog="python -m ddpwm.bench.report", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=DEFAULT_OUT, help="the page to write (default: %(default)s, from the cwd)")
    ap.add_argument("--tasks", nargs="+", default=["pusht", "wall"])
    ap.add_argument("--batches", nargs="+", type=int, default=[128, 300])
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--throughput-json", nargs="+", default=None, help="reuse these throughput runs")
    ap.add_argument("--mpc-samples", type=int, default=30, help="CEM samples measured (rescaled to 300)")
    ap.add_argument("--mpc-iterations", type=int, default=1, help="CEM iterations measured (rescaled to 30)")
    ap.add_argument("--mpc-json", default=None, help="reuse a `ddpwm.bench.planning --json` file")
    ap.add_argument("--train-steps", type=int, default=3)
    ap.add_argument("--train-json", default=None, help="reuse a `ddpwm.bench.training --json` file")
    ap.add_argument("--skip", nargs="*", default=[], choices=["flops", "throughput", "mpc", "train"])
    ap.add_argument("--attach", nargs="*", default=[], help="text files (e.g. `throughput --profile` output) to include")
    args = ap.parse_args(argv)
    command = "python -m ddpwm.bench.report " + " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:]))
    return write_report(args.out, args, command)


def write_report(out: str | Path, args: argparse.Namespace, command: str) -> str:
    """Run the measurements ``args`` (``main``'s options) ask for and write the page to ``out`` atomically;
    ``command`` is what the page says it was measured with. Returns the page."""
    started = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M")
    load0 = os.getloadavg()[0]
    info = machine()
    sections: dict[str, str] = {}
    raw: dict[str, Any] = {}
    if "flops" not in args.skip:
        f = flops.run(args.tasks)
        raw["flops"] = f
        sections["FLOPs per forward, one sample (Table 2)"] = (
            "`python -m ddpwm.bench.flops`; G = 10^9 FLOPs, 2 per multiply-add, DDP-WM at k = k_min = 32.\n\n"
            + flops.format_table(f) + "\n\n" + flops.PAPER_NOTE + "\n\nOur LRM computes its queries for all 196 "
            "patches (one dense op) where the reference release counts background queries only: 0.16 G vs 0.14 G.")
    if "throughput" not in args.skip:
        if args.throughput_json:
            tp = load_throughput(args.throughput_json)
            how = "raw runs of `python -m ddpwm.bench.throughput` reused from " + ", ".join(
                f"`{s['path']}` (reps {s['reps']})" for s in tp["sources"])
        else:
            tp = throughput.run(args.tasks, args.batches, reps=args.reps)
            how = f"`python -m ddpwm.bench.throughput --reps {args.reps}`"
        raw["throughput"] = tp
        sections["Single-step throughput (Table 3)"] = (
            f"{how}; samples/s = batch / median seconds of one `wm.predict` step; models alternate in one process. "
            "The paper: 2080 Ti, batch 128, Push-T 170 vs 1563 (9.2x), Wall 802 vs 2170 (2.7x).\n\n"
            + throughput.format_table(tp) + "\n\n" + "\n".join(f"- {s}" for s in speedup_summary(tp)))
    if "mpc" not in args.skip:
        if args.mpc_json:
            mpc, why = json.loads(Path(args.mpc_json).read_text()), None
        else:
            mpc, why = optional_bench("ddpwm.bench.planning", ["--settings", "pusht", "--samples",
                                                              str(args.mpc_samples), "--iterations",
                                                              str(args.mpc_iterations)])
        raw["mpc"] = mpc
        src = f" (reused from `{args.mpc_json}`)" if args.mpc_json else ""
        sections["MPC decision time (Table 4)"] = why or (
            f"`python -m ddpwm.bench.planning --settings pusht --samples {args.mpc_samples} --iterations "
            f"{args.mpc_iterations}`{src}: one CEM plan, horizon 5; the full-plan column rescales linearly to 300 x 30. "
            "The paper (A5880): Push-T 120 s vs 16 s (7.5x).\n\n" + mpc_table(mpc))
    if "train" not in args.skip:
        if args.train_json:
            tr, why = json.loads(Path(args.train_json).read_text()), None
        else:
            tr, why = optional_bench("ddpwm.bench.training", ["--steps", str(args.train_steps)])
        raw["train"] = tr
        if why:
            sections["Training samples/s"] = why
        else:
            rows = "\n".join(f"| {k} | {v:.2f} |" for k, v in tr["samples_per_s"].items())
            sections["Training samples/s"] = (
                f"`python -m ddpwm.bench.training --steps {args.train_steps}`"
                f"{f' (reused from `{args.train_json}`)' if args.train_json else ''}: {tr['config']}, batch {tr['batch']}, "
                f"median of timed steps.\n\n| stage | samples/s |\n|---|---|\n{rows}\n\n(localizer + primary) / dense "
                f"cost per sample: {json.dumps(tr.get('cost_ratio_localizer_plus_primary_over_dense'))}")
    for path in args.attach:
        sections[f"Attached: `{path}`"] = "```\n" + Path(path).read_text().rstrip() + "\n```"
    finished = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M")
    sections["Raw figures"] = "```json\n" + json.dumps(raw, default=float) + "\n```"
    text = render(sections, command, info, (load0, os.getloadavg()[0]), started, finished)
    write_text_atomic(out, text)
    print(text)
    return text


if __name__ == "__main__":
    main()

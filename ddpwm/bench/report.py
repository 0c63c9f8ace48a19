"""docs/benchmarks.md, rendered from the benchmark records committed in ``docs/results/bench/``.

    python -m ddpwm.bench.report              # re-render docs/benchmarks.md from the records (byte for byte)
    python -m ddpwm.bench.report --check      # exit 1 when docs/benchmarks.md is not what the records render

Nothing is measured here: every figure of the page is in one of the JSON records of ``RECORDS``, each written by
the command it carries (``command``), with the machine, the start and end time and the load average (1 min) of
its run; the page prints them beside each table. ``notes.md`` of the same folder (hand-written reading notes:
profiles, what was removed and why) is included verbatim. Each sub-folder holding records is another run (another
machine, or the same one rerun): its tables follow the main ones, and a last table sets every target ratio of each
run beside the main run's, with the relative difference against ``AGREEMENT``. Run from the repository root (or
give ``--records`` and ``--out``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from ddpwm.bench import accuracy, flops, official, throughput
from ddpwm.utils.io import write_text_atomic
from ddpwm.utils.results import markdown_table

DEFAULT_OUT = "docs/benchmarks.md"
DEFAULT_RECORDS = "docs/results/bench"

#: record name -> (file, how to make it)
RECORDS = {
    "official_ddpwm": "official_ddpwm.json",
    "official_dense": "official_dense.json",
    "throughput": "throughput.json",
    "planning": "planning.json",
    "accuracy": "accuracy.json",
    "flops": "flops.json",
}

#: the speed targets the report checks against: (what, threshold)
TARGETS = {
    "ddpwm_fp32": ("DDP-WM fp32 / official fp32", 1.4),
    "ddpwm_bf16": ("DDP-WM bf16 / official bf16", 3.0),
    "ddpwm_bf16_vs_fp32": ("DDP-WM bf16 / official fp32", 6.0),
    "dense": ("dense / DINO-WM ViTPredictor, same dtype", 2.0),
    "decision": ("CEM decision, dense s / DDP-WM s", 10.0),
}

#: how far a rerun's ratio may lie from the main run's and still count as reproducing it
AGREEMENT = 0.15

#: the paper's single-step speedups (Table 3, 2080 Ti, batch 128) and decision times (Table 4, A5880)
PAPER_SPEEDUP = {"pusht": 9.2, "wall": 2.7}


def load_records(folder: str | Path) -> dict[str, Any]:
    folder = Path(folder)
    return {name: json.loads((folder / f).read_text()) for name, f in RECORDS.items() if (folder / f).is_file()}


def load_runs(folder: str | Path) -> dict[str, dict[str, Any]]:
    """The records of each sub-folder of ``folder`` that holds any (another run), by the sub-folder's name."""
    runs = {}
    for sub in sorted(p for p in Path(folder).iterdir() if p.is_dir()):
        recs = load_records(sub)
        if recs:
            runs[sub.name] = recs
    return runs


def provenance(rec: dict) -> str:
    m = rec.get("machine", {})
    return (f"Measured {rec.get('started', '?')} to {rec.get('finished', '?')} on {m.get('cpu', '?')} "
            f"({m.get('cores', '?')} cores, torch {m.get('torch', '?')}, {m.get('torch_threads', '?')} thread(s), GPU "
            f"{m.get('gpu', '?')}), load average {rec.get('load_average_start', float('nan')):.1f} at the start, "
            f"{rec.get('load_average_end', float('nan')):.1f} at the end, with:\n\n    {rec.get('command', '?')}")


def target_values(recs: dict) -> list[tuple[str, str, float]]:
    """Every target ratio the records measure: (key of ``TARGETS``, setting, value)."""
    rows = []

    def add(key, setting, value):
        rows.append((key, setting, float(value)))

    for r in official.ratios(recs.get("official_ddpwm", {"runs": []})):
        if r["dtype"] == "fp32":
            add("ddpwm_fp32", f"batch {r['batch']}", r["ratio"])
        else:
            add("ddpwm_bf16", f"batch {r['batch']}", r["ratio"])
            if "ratio_vs_theirs_fp32" in r:
                add("ddpwm_bf16_vs_fp32", f"batch {r['batch']}", r["ratio_vs_theirs_fp32"])
    for r in official.ratios(recs.get("official_dense", {"runs": []})):
        add("dense", f"batch {r['batch']}, {r['dtype']}", r["ratio"])
    for r in recs.get("planning", {}).get("rows", []):
        if "speedup" in r:
            add("decision", f"{r['setting']}, {r['dtype']}", r["speedup"])
    return rows


def target_rows(recs: dict) -> list[list[Any]]:
    rows = []
    for key, setting, value in target_values(recs):
        what, thr = TARGETS[key]
        rows.append([what, setting, f"{value:.2f}x", f">= {thr}x", "met" if value >= thr else
                     f"missed ({value / thr:.0%} of the target)"])
    return rows


def machine_name(recs: dict) -> str:
    """The CPU (and GPU) the records were measured on, from the first record that says."""
    for rec in recs.values():
        m = rec.get("machine") or {}
        if m:
            gpu, isa = m.get("gpu"), m.get("cpu_capability")
            return (f"{m.get('cpu', '?')}" + (f", {isa}" if isa else "")
                    + ("" if "fast_bf16" not in m else ", bf16 units" if m["fast_bf16"] else ", no bf16 units")
                    + (f", GPU {gpu}" if gpu and gpu != "none" else ""))
    return "?"


#: the single-step speedup of the throughput records, compared across runs beside the targets
STEP_SPEEDUP = "single step, dense s / DDP-WM s (k_min)"


def ratio_values(recs: dict) -> list[tuple[str, str, float]]:
    """The target ratios (``target_values``) and the throughput record's single-step speedups: (what, setting,
    value)."""
    rows = [(TARGETS[k][0], st, v) for k, st, v in target_values(recs)]
    for r in sorted(recs.get("throughput", {}).get("runs", []), key=lambda r: (r["task"], r["batch"], r["dtype"])):
        v = r["results"].get("ddpwm@k_min")
        if v and "speedup" in v:
            rows.append((STEP_SPEEDUP, f"{r['task']}, batch {r['batch']}, {r['dtype']}", float(v["speedup"])))
    return rows


def agreement_rows(main: dict, runs: dict[str, dict]) -> list[list[Any]]:
    """Each run's ratios (``ratio_values``) beside the main run's: the relative difference and whether it is
    within ``AGREEMENT``; a ratio only the other run measured is listed with a dash."""
    base = {(w, st): v for w, st, v in ratio_values(main)}
    rows = []
    for name, recs in runs.items():
        for what, setting, value in ratio_values(recs):
            ref = base.get((what, setting))
            if ref is None:
                rows.append([name, what, setting, "-", f"{value:.2f}x", "-", "not in the main run"])
                continue
            diff = value / ref - 1
            rows.append([name, what, setting, f"{ref:.2f}x", f"{value:.2f}x", f"{diff:+.0%}",
                         "yes" if abs(diff) <= AGREEMENT else "no"])
    return rows


def planning_table(rec: dict) -> str:
    rows = []
    for r in rec["rows"]:
        if "kind" in r:
            rows.append([r["setting"], r["dtype"], r["kind"], f"{r['episodes']} x {r['samples']} x {r['horizon']}",
                         r["iterations"], ", ".join(f"{s:.2f}" for s in r["seconds"]), f"{r['measured_s']:.2f}",
                         f"{r['full_plan_s']:.1f} ({r['full_samples']} x {r['full_iterations']})",
                         "yes" if r["full_plan_extrapolated"] else "no",
                         f"{r['load_average'][0]:.1f}, {r['load_average'][1]:.1f}"])
    table = markdown_table(["setting", "dtype", "model", "episodes x samples x horizon", "iterations timed",
                            "seconds (each repetition)", "median s", "full plan s (samples x iterations)",
                            "rescaled", "load average"], rows)
    speed = [f"- {r['setting']}, {r['dtype']}: DDP-WM {r['speedup']:.2f}x faster per decision than dense"
             for r in rec["rows"] if "speedup" in r]
    return table + "\n\n" + "\n".join(speed)


def throughput_summary(rec: dict) -> str:
    out = []
    for r in sorted(rec["runs"], key=lambda r: (r["task"], r["batch"], r["dtype"])):
        v = r["results"].get("ddpwm@k_min")
        if v and "speedup" in v:
            paired = throughput.paired_speedup(r["results"]["dense"]["seconds"], v["seconds"])
            ref = PAPER_SPEEDUP.get(r["task"])
            out.append(f"- {r['task']} batch {r['batch']} {r['dtype']}: {v['speedup']:.2f}x at k = k_min (ratio of "
                       f"medians), {paired:.2f}x paired, load average {r['load_average'][0]:.1f} -> "
                       f"{r['load_average'][1]:.1f}{f'; the paper: {ref}x' if ref else ''}")
    return "\n".join(out)


def render(recs: dict, notes: str | None, runs: dict[str, dict] | None = None) -> str:
    """The page: the main records' sections, then each other run's (``runs``, by folder name) and the agreement
    of their ratios, then the notes."""
    parts = [
        "# Efficiency benchmarks",
        "",
        "Rendered by `python -m ddpwm.bench.report` from the records in `docs/results/bench/` (the raw figures, "
        "committed; each table says which command wrote its record, when, on what machine and under what load). "
        "Models are the paper-scale configs (`paper_config`) with random weights: the cost does not depend on the "
        "weights, only on the number of patches DDP-WM's localizer flags, which is pinned "
        "(`ddpwm.bench.common.changed_patches`). The machine's cores are shared with other jobs: a load average "
        "above the core count slows every time; the models alternate within a run, so the ratios suffer less.",
    ]
    parts += sections(recs, "##")
    for name, other in (runs or {}).items():
        parts += ["", f"## Another run: `{name}` ({machine_name(other)})", "",
                  f"The records in `docs/results/bench/{name}/`, rendered as the ones above."]
        parts += sections(other, "###")
    if runs:
        parts += ["", "## The ratios across runs", "",
                  f"Each target ratio and single-step speedup of another run beside the main run's (the tables at "
                  f"the top); a rerun "
                  f"reproduces a ratio when it lies within {AGREEMENT:.0%} of it.", "",
                  markdown_table(["run", "target", "setting", "main run", "this run", "difference",
                                  f"within {AGREEMENT:.0%}"], agreement_rows(recs, runs))]
    if notes:
        parts += ["", notes.rstrip()]
    return "\n".join(parts) + "\n"


def sections(recs: dict, h: str) -> list[str]:
    """The tables of one run's records, under headings of level ``h``."""
    parts: list[str] = []
    if recs:
        parts += ["", f"{h} Speed targets", "",
                  "Push-T paper config, history 3, k = 32, one thread. bf16 = the planner's fast path (`eval.dtype`, "
                  "`ddpwm.models.precision`); the official code in bf16 = its model and inputs cast to bf16.", "",
                  markdown_table(["target", "setting", "measured", "target", "status"], target_rows(recs))]
    for key, title in (("official_ddpwm", "DDP-WM against the official release (DDP_Predictor)"),
                       ("official_dense", "The dense model against DINO-WM's ViTPredictor")):
        if key in recs:
            rec = recs[key]
            parts += ["", f"{h} {title}", "", provenance(rec), "",
                      f"References: {', '.join(f'{k} @ {v}' for k, v in rec.get('references', {}).items())}; median "
                      f"of {rec['reps']} calls per model, {rec['warmup']} first; samples/s = batch / median s.", "",
                      official.format_table(rec)]
    if "throughput" in recs:
        rec = recs["throughput"]
        parts += ["", f"{h} Single-step throughput, DDP-WM vs dense (Table 3)", "", provenance(rec), "",
                  "samples/s = batch / median seconds of one `wm.predict` step from a full history window; the models "
                  f"alternate in one process, median of {rec['reps']}, warm-up at the timed batch. The paper: 2080 Ti, "
                  "batch 128, Push-T 170 vs 1563 (9.2x), Wall 802 vs 2170 (2.7x).", "",
                  throughput.format_table(rec), "", throughput_summary(rec)]
    if "planning" in recs:
        rec = recs["planning"]
        parts += ["", f"{h} MPC decision time (Table 4)", "", provenance(rec), "",
                  "One CEM plan (`CEMPlanner.plan` over `rollout_cost`: grouped rollouts, the sparse cost mask), "
                  "horizon 5, DDP-WM flagging 20 patches (k = k_min = 32). The full-plan column rescales the measured "
                  "iterations linearly to 300 samples x 30 iterations (each iteration is the same batched rollout) "
                  "and says so. The paper (A5880): Push-T 120 s vs 16 s (7.5x).", "", planning_table(rec)]
    if "accuracy" in recs:
        rec = recs["accuracy"]
        parts += ["", f"{h} Accuracy of the bf16 fast path", "", provenance(rec), "",
                  f"Rollouts of horizon {rec['horizon']} in bf16 (`inference_copy`) against the same model in fp32, "
                  "seeded fixed inputs; errors of the visual tokens per predicted step (relative RMS: "
                  "||bf16 - fp32|| / ||fp32||).", "", accuracy.format_table(rec["rows"])]
    if "flops" in recs:
        rec = recs["flops"]
        parts += ["", f"{h} FLOPs per forward, one sample (Table 2)", "", provenance(rec), "",
                  "G = 10^9 FLOPs, 2 per multiply-add, DDP-WM at k = k_min = 32; the dense model's full forward over "
                  "the window (its `predict` skips the last block's outputs at the earlier frames).", "",
                  flops.format_table(rec["results"]), "", flops.PAPER_NOTE]
    return parts


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ddpwm.bench.report", description=__doc__.split("\n\n")[0])
    ap.add_argument("--records", default=DEFAULT_RECORDS, help="the folder of the records (default: %(default)s)")
    ap.add_argument("--out", default=DEFAULT_OUT, help="the page (default: %(default)s)")
    ap.add_argument("--check", action="store_true", help="only compare: exit 1 when the page differs")
    args = ap.parse_args(argv)
    notes = Path(args.records) / "notes.md"
    text = render(load_records(args.records), notes.read_text() if notes.is_file() else None, load_runs(args.records))
    out = Path(args.out)
    if args.check:
        same = out.is_file() and out.read_text() == text
        print(f"{out}: {'up to date' if same else 'differs from what ' + args.records + ' renders'}")
        return 0 if same else 1
    write_text_atomic(out, text)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The layering of ddpwm, checked statically (``ast`` over every ``ddpwm/**.py``, function-local imports included).

Dependencies point downward; a package may import only the packages listed for it in ``ALLOWED``:

    entry points   train.py, plan.py, ddpwm.demo                         (the top: they may use every layer below,
                                                                          tools included; nothing imports them)
    callbacks      Lightning callbacks (callbacks/ or ddpwm.callbacks)   (use planning; only entry points import them)
    bench          ddpwm.bench: the benchmarks of every layer            (the top: nothing in ddpwm imports it)
    analysis       ddpwm.analysis: the paper's analyses                  (may not import bench)
    datamodules    ddpwm.datamodules: the Lightning DataModule           (only bench imports it)
    interop, zoo   tools: checkpoints in (their releases) and out (zoo)  (use the library; nothing imports them)
    ---------------------------------------------------------------- the library below --------------------------
    training       one LightningModule per stage                         (uses checkpoints, models, data)
    planning       CEM, costs, the MPC loop                              (uses checkpoints, models, envs, data)
    checkpoints    ddpwm.checkpoints: save/load/verify/rebuild           (uses models)
    data           MCAP layout, collect, ingest, caches, windows         (uses envs)
    models, envs   plain torch / gymnasium                               (use nothing of ddpwm but themselves)
    utils, conf    ddpwm.utils; ddpwm.conf, the Hydra configs            (used by all; models and envs read no conf)

So bench -> analysis is allowed and analysis -> bench is not: no cycle between the two tool layers, and
training and planning never import each other. Nothing in ddpwm imports ``callbacks``, ``train``, ``plan`` or a
top-level ``datamodules`` (the installed package claims only the name ``ddpwm``).
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LIBRARY = {"utils", "conf", "envs", "models", "data", "checkpoints", "training", "planning"}
ALLOWED = {
    "utils": {"utils"},
    "conf": {"conf"},  # the configs shipped inside the package (data; a package only once they moved there)
    "envs": {"envs", "utils"},
    "models": {"models", "utils"},
    "data": {"data", "envs", "utils", "conf"},
    "checkpoints": {"checkpoints", "models", "utils"},
    "training": {"training", "checkpoints", "data", "models", "utils", "conf"},
    "planning": {"planning", "checkpoints", "data", "envs", "models", "utils", "conf"},
    "datamodules": {"datamodules", "data", "models", "utils", "conf"},
    "interop": {"interop", "checkpoints", "models", "envs", "data", "utils", "conf"},  # a tool: python -m ddpwm.interop
    "zoo": {"zoo", "checkpoints", "models", "envs", "planning", "utils"},  # a tool: python -m ddpwm.zoo
    "analysis": LIBRARY | {"analysis"},
    "bench": LIBRARY | {"analysis", "bench", "datamodules"},
    "demo": LIBRARY | {"analysis", "bench"},  # the main job: doing nothing (analysis), the decision timing (bench)
    "callbacks": LIBRARY | {"callbacks"},  # a row for when callbacks/ moves into the package
}
#: top-level names outside the package that ddpwm must never import
OUTSIDE = {"callbacks", "train", "plan", "datamodules"}


def imports(tree: ast.AST, module: str) -> list[tuple[int, list[str]]]:
    """``(line, module names)`` of every ``import`` / ``from ... import`` in ``tree`` (relative ones resolved
    against ``module``); ``from pkg import name`` names ``pkg`` and ``pkg.name`` (``name`` may be a submodule)."""
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.append((node.lineno, [a.name for a in node.names]))
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(module.split(".")[: -node.level] + ([base] if base else []))
            out.append((node.lineno, [base] + [f"{base}.{a.name}" for a in node.names]))
    return out


def check(rel: str, source: str) -> list[str]:
    """The import statements of the file ``rel`` (``ddpwm/<layer>/...py``) with ``source`` that break
    ``ALLOWED``, one message each."""
    parts = Path(rel).with_suffix("").parts
    src, module = parts[1], ".".join(parts)
    found = []
    for line, names in sorted(imports(ast.parse(source, rel), module)):
        for name in names:
            top, *rest = name.split(".")
            if top in OUTSIDE:
                found.append(f"{rel}:{line} imports {name} (outside the package)")
                break
            if top == "ddpwm" and rest and rest[0] in ALLOWED and rest[0] not in ALLOWED[src]:
                found.append(f"{rel}:{line} ({src}) imports {name} ({rest[0]})")
                break
    return found


def test_every_package_has_a_layer():
    packages = {p.name for p in (ROOT / "ddpwm").iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    modules = {p.stem for p in (ROOT / "ddpwm").glob("*.py") if p.stem != "__init__"}
    assert packages | modules <= set(ALLOWED), "give every ddpwm package its row in ALLOWED (docstring order)"


def test_imports_point_downward():
    found = []
    for path in sorted((ROOT / "ddpwm").rglob("*.py")):
        if path != ROOT / "ddpwm" / "__init__.py":
            found += check(str(path.relative_to(ROOT)), path.read_text())
    assert found == []


def test_the_check_sees_wrong_arrows():
    bad = ("import ddpwm.bench.common\nfrom ddpwm import analysis\nfrom ..training import base\n"
           "def f():\n    from datamodules import TrajectoryDataModule\n")
    assert len(check("ddpwm/models/x.py", bad)) == 4
    assert check("ddpwm/bench/x.py", "from ddpwm.analysis import common\nfrom ddpwm.datamodules import X\n") == []
    assert check("ddpwm/analysis/x.py", "from ddpwm.bench import common\n")
    assert check("ddpwm/planning/x.py", "from ddpwm.training.base import StageModule\n")

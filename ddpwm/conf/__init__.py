"""The Hydra configs of every ddpwm entry point, shipped inside the package (as ``hydra/conf`` is in Hydra).

``train.py``, ``pretrain.py``, ``plan.py``, the ``python -m ddpwm.*`` apps and the tests all read them from
:func:`config_dir`, so an installed ddpwm (editable or not) needs no checkout beside it. The groups and what
each sets: README.md ("Configuration") and docs/ARCHITECTURE.md.
"""

from __future__ import annotations

from pathlib import Path

CONFIG_DIR = Path(__file__).resolve().parent


def config_dir() -> Path:
    """The folder holding ``train.yaml``, ``pretrain.yaml``, ``plan.yaml``, ... and the config groups."""
    return CONFIG_DIR

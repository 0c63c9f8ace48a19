"""OmegaConf helpers shared by the entry points: resolvers, plain-container conversion, config dumps."""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, ListConfig, OmegaConf

from ddpwm.utils.io import write_text_atomic


def register_resolvers() -> None:
    """``${abspath:outputs}`` -> absolute path against the current directory (idempotent)."""
    if not OmegaConf.has_resolver("abspath"):
        OmegaConf.register_new_resolver("abspath", lambda p: str(Path(p).expanduser().resolve()))


register_resolvers()


def to_plain(cfg: Any) -> Any:
    """A resolved OmegaConf node as plain dicts/lists/scalars (what ``torch.load(weights_only=True)`` reads)."""
    if isinstance(cfg, (DictConfig, ListConfig)):
        return OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True)
    if isinstance(cfg, dict):
        return {str(k): to_plain(v) for k, v in cfg.items()}
    if isinstance(cfg, (list, tuple)):
        return [to_plain(v) for v in cfg]
    return cfg


def save_config(cfg: DictConfig, path: str | Path) -> None:
    """Write the resolved config as YAML, atomically (``ddpwm.utils.io.write_text_atomic``)."""
    write_text_atomic(path, OmegaConf.to_yaml(cfg, resolve=True))


@contextlib.contextmanager
def torch_threads(n: int | None):
    """Run the block with ``torch.set_num_threads(n)`` (None: unchanged), restoring the previous count after.

    Tiny models (smoke runs, tests) are much faster on one thread on a busy machine: with more threads than free
    cores, every small op pays for thread synchronisation.
    """
    import torch

    before = torch.get_num_threads()
    if n:
        torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(before)

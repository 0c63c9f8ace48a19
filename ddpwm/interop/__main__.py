"""python -m ddpwm.interop: convert a DINO-WM or official DDP-WM checkpoint into a ddpwm checkpoint.

    python -m ddpwm.interop --from dino_wm --ckpt RUN/checkpoints/model_latest.pth [--decoder PATH] --out OUT.ckpt
    python -m ddpwm.interop --from ddp_wm --ckpt RUN/checkpoints/model_latest.pth --out OUT.ckpt

See docs/interop.md.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys

from ddpwm.interop.api import SOURCES, import_checkpoint
from ddpwm.interop.common import ImportRefused
from ddpwm.utils.io import UnsafeOrBadFile


def _kv(items: list[str]) -> dict:
    import yaml

    out = {}
    for item in items:
        if "=" not in item:
            raise SystemExit(f"--encoder expects KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        out[k] = yaml.safe_load(v)
    return out


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(prog="python -m ddpwm.interop", description=__doc__.split("\n")[0])
    p.add_argument("--from", dest="source", required=True, choices=SOURCES)
    p.add_argument("--ckpt", required=True, help="their checkpoints/model_latest.pth (or a DDP_Predictor state dict)")
    p.add_argument("--out", required=True, help="the ddpwm checkpoint to write")
    p.add_argument("--decoder", default=None, help="a DINO-WM file with the VQVAE decoder (default: the one in --ckpt)")
    p.add_argument("--decoder-out", default=None, help="default: OUT with .decoder before the suffix")
    p.add_argument("--config", default=None, help="the run's hydra.yaml (default: found beside the checkpoint)")
    p.add_argument("--no-config", action="store_true", help="read no run config")
    p.add_argument("--env", default=None,
                   help="task (wall, pusht, pointmaze, rope, granular); default: the run config's")
    p.add_argument("--frameskip", type=int, default=None)
    p.add_argument("--stats", default=None, help="action/proprio normalisation: JSON or a ddpwm dataset folder")
    p.add_argument("--encoder", nargs="*", default=[], metavar="KEY=VALUE",
                   help="encoder config overrides (ddpwm/conf/encoder/dinov2.yaml keys, e.g. weights=PATH)")
    p.add_argument("--encoders", default=None, help="ddp_wm: a file with action_encoder / proprio_encoder")
    p.add_argument("--fusion-heads", type=int, default=None, help="ddp_wm: default the run config's or 4")
    p.add_argument("--lrm-heads", type=int, default=None, help="ddp_wm: default the run config's or 4")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    config = False if a.no_config else (a.config or True)
    try:
        res = import_checkpoint(a.source, a.ckpt, a.out, decoder=a.decoder, decoder_out=a.decoder_out, config=config,
                                env=a.env, frameskip=a.frameskip, stats=a.stats, encoder=_kv(a.encoder),
                                encoders=a.encoders, fusion_heads=a.fusion_heads, lrm_heads=a.lrm_heads)
    except (ImportRefused, UnsafeOrBadFile, FileNotFoundError) as e:
        print(f"refused: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    print(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()

"""``import_checkpoint``: one reference checkpoint -> ddpwm checkpoint files (what ``python -m ddpwm.interop`` runs)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Mapping

from ddpwm.interop import common
from ddpwm.interop.common import ImportRefused
from ddpwm.utils.io import file_sha256

log = logging.getLogger(__name__)

SOURCES = ("dino_wm", "ddp_wm")
#: the reference commits the importers were checked against (tests/interop/fixtures/README.md)
CHECKED_AGAINST = {"dino_wm": "gaoyuezhou/dino_wm@0a9492fa12044b852ae9e001cc74604b79c8bb0c",
                   "ddp_wm": "HCPLab-SYSU/DDP-WM@14aa459a05cd84a7b7fdb69db139a7876ab991ea"}


def default_decoder_out(out: Path) -> Path:
    return out.with_name(out.stem + ".decoder" + (out.suffix or ".ckpt"))


def import_checkpoint(
    source: str,
    ckpt: str | Path,
    out: str | Path,
    *,
    decoder: str | Path | None = None,
    decoder_out: str | Path | None = None,
    config: str | Path | None | bool = True,
    env: str | None = None,
    frameskip: int | None = None,
    stats: str | Path | None = None,
    encoder: Mapping[str, Any] | None = None,
    encoders: str | Path | None = None,
    fusion_heads: int | None = None,
    lrm_heads: int | None = None,
) -> dict[str, Any]:
    """Convert ``ckpt`` of ``source`` (``dino_wm`` | ``ddp_wm``) into ``out`` (+ the decoder into ``decoder_out``).

    ``config``: the run's hydra.yaml (True: look beside the checkpoint; False/None: none). ``encoder``: the encoder
    config (default ``ddpwm/conf/encoder/dinov2.yaml``'s, DINOv2 ViT-S/14 at 196 px, weights given the usual ways).
    ``stats``: action/proprio normalisation (JSON or a ddpwm dataset folder); without it the model loads but
    ``plan.py`` refuses it. Returns {"model": path, "decoder": path?, "kind", "notes", "meta"}.
    """
    if source not in SOURCES:
        raise ImportRefused(f"--from must be one of {list(SOURCES)}, got {source!r}")
    ckpt, out = Path(ckpt), Path(out)
    if config is True:
        cfg_path = common.find_run_config(ckpt)
    elif config in (False, None):
        cfg_path = None
    else:
        cfg_path = Path(config)
    run_cfg = common.read_run_config(cfg_path)
    enc_cfg = common.encoder_config(encoder)

    if source == "dino_wm":
        from ddpwm.interop import dino_wm

        payload = dino_wm.load(ckpt)
        if not isinstance(payload, dict):
            raise ImportRefused(f"{ckpt} is not a DINO-WM checkpoint dict (got {type(payload).__name__})")
        imp = dino_wm.convert_predictor(payload, run_cfg, visual_dim=None)
        dec_src = dino_wm.load(decoder, what="DINO-WM decoder") if decoder else payload.get("decoder")
        if dec_src is not None:
            imp.decoder = dino_wm.convert_decoder(dec_src)
    else:
        from ddpwm.interop import ddp_wm

        payload = ddp_wm.load(ckpt)
        enc_payload = ddp_wm.load(encoders, what="DDP-WM encoders file") if encoders else None
        imp = ddp_wm.convert(payload, run_cfg, encoders=enc_payload, fusion_heads=fusion_heads, lrm_heads=lrm_heads)
        if decoder:
            from ddpwm.interop import dino_wm

            imp.decoder = dino_wm.convert_decoder(dino_wm.load(decoder, what="decoder (DINO-WM VQVAE)"))
        elif isinstance(payload, dict) and payload.get("decoder") is not None:
            from ddpwm.interop import dino_wm

            imp.decoder = dino_wm.convert_decoder(payload["decoder"])

    visual_dim = imp.config.visual_dim
    if imp.decoder is not None and imp.decoder[0].in_dim != visual_dim:
        raise ImportRefused(f"the decoder takes {imp.decoder[0].in_dim}-d tokens, the model's are {visual_dim}-d")
    data = common.resolve_task(env, run_cfg, imp.action_dim, imp.proprio_dim, frameskip, imp.num_hist)
    enc_meta, enc = common.build_encoder_meta(enc_cfg, visual_dim, imp.config.num_patches)
    data = {**data, "image_size": int(enc.image_size)}
    data = {k: data[k] for k in ("env_id", "frameskip", "num_hist", "image_size", "action_dim", "env_action_dim",
                                 "proprio_dim")}
    stats_d = common.read_stats(stats, data["env_action_dim"], data["proprio_dim"])
    source_meta = {"source": source, "file": str(ckpt.resolve()), "sha256": file_sha256(ckpt),
                   "run_config": str(cfg_path) if cfg_path else None, "checked_against": CHECKED_AGAINST[source]}
    dec_out = Path(decoder_out) if decoder_out else default_decoder_out(out)
    written = common.write_checkpoints(imp, out, enc_meta, data, stats_d, source_meta,
                                       dec_out if imp.decoder is not None else None)
    if stats_d is None:
        log.warning("no --stats given: %s loads, but plan.py needs the action/proprio normalisation of the data it"
                    " was trained on (--stats DATA_DIR or stats.json)", out)
    return {**{k: str(v) for k, v in written.items()}, "kind": imp.kind, "notes": imp.notes,
            "meta": {"data": data, "encoder": enc_meta["name"], "stats": stats_d is not None}}

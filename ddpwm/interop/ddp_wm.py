"""DDP-WM checkpoints (github.com/HCPLab-SYSU/DDP-WM) -> the ddpwm DDP-WM model in its official-compatible variant.

Their ``train.py`` saves ``checkpoints/model_latest.pth`` = ``{"dataset_info", "epoch", "predictor":
DDP_Predictor.state_dict(), "predictor_optimizer", "action_encoder", "proprio_encoder"}`` (state dicts, read with
``weights_only=True``). A bare ``DDP_Predictor`` state dict is read too; its action/proprio encoders then come from
``--encoders FILE`` (a file holding ``action_encoder`` and ``proprio_encoder``). Sizes the weights do not hold
(the heads of the two ``nn.MultiheadAttention`` layers) come from the run config (``predictor.history_fusion.
n_heads``, ``predictor.lrm.n_heads``) or the release's defaults (4, 4).

The release differs from ddpwm's DDP-WM (docs/ARCHITECTURE.md, "Official releases"); the import sets the options
that reproduce its forward pass:

- fusion ``norm="post"`` (LN(z + CA), positions on the keys only), ``temporal_index="start"``;
- localizer ``head_hidden`` = the ViT width (212), ``head_act="relu"``; its ViT has no qkv bias (ours 0);
- primary ``pad_as_foreground=True``: the k = max(32, changed) selected patches are all predicted, padding too;
  its position table has 196 rows, the first N are used;
- LRM ``residual="fused"``, ``norm="post"``, ``key_pos=True``;
- ``token_feedback=True`` (rollouts feed the predicted frame back whole, proprio from patch 0).

The padding is drawn from the global torch RNG as theirs (``torch.rand(B, N)``), so with the same seed the same
patches are chosen. Their inference crashes at batch > 1 when any background token exists (a ``.view`` of a
non-contiguous tensor); the imported model runs any batch, but, as the release's selection does, it shares k and
the noise draw across the batch, so at batch > 1 a sample's padding (and so its prediction) depends on the others.
Equivalence is checked at batch 1.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from ddpwm.interop.common import (
    Imported,
    ImportRefused,
    cfg_get,
    mha_weights,
    prefixed,
    step_embedding,
    take,
    vit_weights,
)
from ddpwm.interop.safe_load import load_reference_file

#: DDP-WM's ViTPredictor is built without ``dim_head``: its default 64
DIM_HEAD = 64
#: ``force_fixed_k_mask``'s k_min
K_MIN = 32


def load(path: str | Path, what: str = "DDP-WM checkpoint") -> Any:
    """Read a DDP-WM file (state dicts) without running anything from it."""
    return load_reference_file(path, (), what=what)


def _is_state_dict(obj: Any) -> bool:
    return isinstance(obj, dict) and bool(obj) and all(isinstance(v, torch.Tensor) for v in obj.values())


def split_payload(payload: Any, encoders: Any = None) -> tuple[dict, dict, dict]:
    """(predictor, action encoder, proprio encoder) state dicts of a DDP-WM file (+ ``--encoders`` file)."""
    if _is_state_dict(payload) and any(k.startswith("history_fusion.") for k in payload):
        pred, src = payload, encoders
        if src is None:
            raise ImportRefused("this is a bare DDP_Predictor state dict, which holds no action/proprio encoders: give "
                                "--encoders FILE (e.g. the run's model_latest.pth) or convert the model_latest.pth")
    elif isinstance(payload, dict) and "predictor" in payload:
        pred, src = payload["predictor"], payload if encoders is None else encoders
    else:
        got = sorted(payload)[:8] if isinstance(payload, dict) else type(payload).__name__
        raise ImportRefused(f"not a DDP-WM checkpoint: expected a model_latest.pth with 'predictor' or a DDP_Predictor"
                            f" state dict (got {got})")
    if not _is_state_dict(pred):
        raise ImportRefused("the DDP-WM predictor entry is not a state dict (their current train.py saves state dicts;"
                            " pickled DDP_Predictor modules are not read)")
    if not isinstance(src, dict) or not all(_is_state_dict(src.get(k)) for k in ("action_encoder", "proprio_encoder")):
        raise ImportRefused("the action/proprio encoder state dicts (action_encoder, proprio_encoder) are missing")
    return pred, src["action_encoder"], src["proprio_encoder"]


def convert(payload: Any, run_cfg: dict, visual_dim: int | None = None, encoders: Any = None,
            fusion_heads: int | None = None, lrm_heads: int | None = None) -> Imported:
    from ddpwm.models.ddpwm import DDPWMConfig

    pred, a_sd, p_sd = split_payload(payload, encoders)
    notes: list[str] = []
    has_primary = any(k.startswith("primary_predictor.") for k in pred)
    has_lrm = any(k.startswith("lrm.") for k in pred)
    if not has_primary:
        raise ImportRefused("the predictor has no primary_predictor (a 'localization' stage checkpoint): it cannot"
                            " predict frames; convert the checkpoint of the 'lrm' stage")
    if not has_lrm:
        notes.append("no LRM in the checkpoint (a 'primary_predictor' stage file): imported as naive sparse, the "
                     "background copied from the current frame - not an inference path of the release")
    used: set = set()
    qpos = take(pred, used, "history_fusion.hist_query_pos")  # (N, D)
    N, D = qpos.shape
    time = pred.get("history_fusion.hist_time_embeds")
    F = 1 if time is None else time.shape[0] + 1
    nf = cfg_get(run_cfg, "predictor.num_frames", cfg_get(run_cfg, "num_hist"))
    if nf is not None and int(nf) != F:
        raise ImportRefused(f"the fusion's time embedding holds {F} frames, the run config num_frames/num_hist {nf}")
    if N < K_MIN:
        raise ImportRefused(f"{N} patches < k_min {K_MIN}: the release's force_fixed_k_mask refuses this size too")

    # fusion
    fh = fusion_heads or int(cfg_get(run_cfg, "predictor.history_fusion.n_heads", 4))
    lh = lrm_heads or int(cfg_get(run_cfg, "predictor.lrm.n_heads", 4))
    for what, h in (("fusion", fh), ("LRM", lh)):
        if D % h:
            raise ImportRefused(f"{what} heads {h} do not divide the token width {D}")
    temporal = torch.zeros(F, D)
    if time is not None:
        temporal[: F - 1] = take(pred, used, "history_fusion.hist_time_embeds")
    fusion = {"query_pos": qpos, "spatial_pos": take(pred, used, "history_fusion.hist_mem_pos"),
              "temporal_pos": temporal,
              **prefixed("ca.attn.", mha_weights(pred, "history_fusion.history_encoder.multihead_attn.", used)),
              "ca.ln_out.weight": take(pred, used, "history_fusion.history_encoder.norm2.weight"),
              "ca.ln_out.bias": take(pred, used, "history_fusion.history_encoder.norm2.bias")}

    # localizer
    red_w = take(pred, used, "localizer.dimensionality_reduction_layer.weight")  # (reduced, Dv)
    reduced, Dv = red_w.shape
    loc_pos = take(pred, used, "localizer.dino_wm_ti.pos_embedding")[0]  # (N, width)
    loc_body, loc = vit_weights(pred, "localizer.dino_wm_ti.", used)
    heads_w = [take(pred, used, f"localizer.cls_head.layers.{i}.weight") for i in (0, 2, 4)]
    heads_b = [take(pred, used, f"localizer.cls_head.layers.{i}.bias") for i in (0, 2, 4)]
    width = loc_pos.shape[1]
    if heads_w[2].shape[0] != 4:
        raise ImportRefused(f"the localizer head gives {heads_w[2].shape[0]} logits per patch (partition_precision);"
                            " ddpwm's localizer gives 4 (2 x 2 sub-patches)")
    if loc["inner"] % DIM_HEAD:
        raise ImportRefused(f"localizer attention width {loc['inner']} is not a multiple of heads of {DIM_HEAD}")
    mlp_ratio = loc["mlp"] / reduced
    if int(mlp_ratio * reduced) != loc["mlp"]:
        raise ImportRefused(f"localizer MLP {loc['mlp']} is not a representable ratio of its width {reduced}")
    localizer = {"proj.weight": red_w, "proj.bias": take(pred, used, "localizer.dimensionality_reduction_layer.bias"),
                 "pos": loc_pos, **prefixed("vit.", loc_body),
                 **{f"head.{j}.weight": w for j, w in zip((0, 2, 4), heads_w)},
                 **{f"head.{j}.bias": b for j, b in zip((0, 2, 4), heads_b)}}

    # primary: a 196-row position table of which the first N are used
    prim_pos = take(pred, used, "primary_predictor.dino_wm.pos_embedding")[0]
    prim_body, prim = vit_weights(pred, "primary_predictor.dino_wm.", used)
    if prim["inner"] % DIM_HEAD:
        raise ImportRefused(f"primary attention width {prim['inner']} is not a multiple of heads of {DIM_HEAD}")
    if prim_pos.shape[0] < N:
        raise ImportRefused(f"the primary's position table has {prim_pos.shape[0]} rows < {N} patches")
    primary = {"pos": prim_pos[:N].clone(), **prefixed("vit.", prim_body)}
    if prim_pos.shape[0] > N:
        notes.append(f"primary position table: {prim_pos.shape[0]} rows in the release (fixed 196), first {N} used")

    lrm = {}
    if has_lrm:
        lrm = {"pos": take(pred, used, "lrm.ape"),
               **prefixed("ca.attn.", mha_weights(pred, "lrm.cross_attn.multihead_attn.", used)),
               "ca.ln_out.weight": take(pred, used, "lrm.cross_attn.norm2.weight"),
               "ca.ln_out.bias": take(pred, used, "lrm.cross_attn.norm2.bias")}
    left = sorted(set(pred) - used)
    if left:
        raise ImportRefused(f"the predictor has weights the importer does not map: {left[:8]}")

    a_w, a_in, ae = step_embedding(a_sd, "action encoder")
    p_w, p_in, pe = step_embedding(p_sd, "proprio encoder")
    problems = []
    if Dv + pe + ae != D:
        problems.append(f"tokens are {D} wide but visual {Dv} + proprio {pe} + action {ae} = {Dv + pe + ae}")
    if reduced + pe + ae != width:
        problems.append(f"the localizer ViT is {width} wide, not {reduced} + {pe} + {ae}")
    if visual_dim is not None and Dv != visual_dim:
        problems.append(f"the visual part is {Dv}-d, the encoder gives {visual_dim}-d tokens")
    info = payload.get("dataset_info") if isinstance(payload, dict) else None
    if isinstance(info, dict) and (info.get("action_dim"), info.get("proprio_dim")) != (a_in, p_in):
        problems.append(f"dataset_info {info} disagrees with the encoders (action {a_in}, proprio {p_in})")
    if problems:
        raise ImportRefused("the DDP-WM checkpoint is inconsistent: " + "; ".join(problems))

    cfg = DDPWMConfig(
        num_patches=N, visual_dim=Dv, proprio_dim=p_in, action_dim=a_in, proprio_emb_dim=pe, action_emb_dim=ae,
        num_hist=F, use_lrm=has_lrm, token_feedback=True,
        fusion=dict(heads=fh, dropout=float(cfg_get(run_cfg, "predictor.history_fusion.dropout", 0.1)),
                    include_current=False, head_dim=None, norm="post", temporal_index="start"),
        localizer=dict(proj_dim=reduced, depth=loc["depth"], heads=loc["inner"] // DIM_HEAD, head_dim=DIM_HEAD,
                       mlp_ratio=mlp_ratio, dropout=0.1, tau=0.5, head_hidden=width, head_act="relu"),
        primary=dict(depth=prim["depth"], heads=prim["inner"] // DIM_HEAD, head_dim=DIM_HEAD, mlp_dim=prim["mlp"],
                     dropout=0.1, k_min=K_MIN, pad_as_foreground=True),
        lrm=dict(heads=lh, dropout=float(cfg_get(run_cfg, "predictor.lrm.dropout", 0.0)), head_dim=None,
                 residual="fused", norm="post", key_pos=True),
    )
    state = {**prefixed("fusion.", fusion), **prefixed("localizer.", localizer), **prefixed("primary.", primary),
             **prefixed("lrm.", lrm), **prefixed("action_encoder.", a_w), **prefixed("proprio_encoder.", p_w)}
    notes += [f"attention heads: fusion {fh}, LRM {lh} (weights do not hold them: run config or release defaults)",
              "official-compatible variant: fusion norm=post, temporal_index=start; localizer head relu, hidden "
              f"{width}; primary pad_as_foreground; LRM residual=fused, norm=post, key_pos; token_feedback"]
    return Imported(kind="ddpwm" if has_lrm else "naive_sparse", config=cfg, state=state, proprio_dim=p_in,
                    action_dim=a_in, num_hist=F, notes=notes)

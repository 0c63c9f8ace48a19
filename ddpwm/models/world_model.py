"""The one WorldModel interface of DDP-WM, naive sparse and the DINO-WM dense baseline (used by the planner).

A latent state is a dict ``z = {"visual": (B, T, N, Dv), "proprio": (B, T, Dp)}`` with the proprio already
embedded (Dp = 10). A model step builds the 404-d tokens ``[visual | proprio | action]`` of the last
``num_hist`` frames, each frame with the action that leads from it to the next one, and predicts the next frame.

The frozen observation encoder may be attached (``attach_encoder``); it is not part of the state dict, since
checkpoints store its config (and ``cache_key``) and rebuild it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
import torch.nn as nn

from ddpwm.models.embeddings import StepEmbedding, tile_tokens
from ddpwm.models.encoders.base import keep_out_of_state_dict


@dataclass
class WorldModelConfig:
    """Fields shared by every world model. Sub-classes add theirs; ``Cfg(**cfg.to_dict())`` round-trips."""

    num_patches: int = 196
    visual_dim: int = 384
    proprio_dim: int = 4  # raw env proprio dims
    action_dim: int = 10  # model-step action = frameskip * env action dim
    proprio_emb_dim: int = 10
    action_emb_dim: int = 10
    num_hist: int = 3
    # True (DINO-WM and DDP-WM releases, ddpwm.interop): a predicted frame is fed back into the rollout whole,
    # each patch keeping its own predicted proprio dims (only the action dims are replaced), and a frame's proprio
    # embedding is read from patch 0 (their ``separate_emb``); False: visual + the mean proprio, re-tiled
    token_feedback: bool = False

    @property
    def token_dim(self) -> int:
        return self.visual_dim + self.proprio_emb_dim + self.action_emb_dim

    @property
    def grid(self) -> int:
        g = int(round(self.num_patches**0.5))
        if g * g != self.num_patches:
            raise ValueError(f"num_patches {self.num_patches} is not a square grid")
        return g

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def nested(cls, value):
    """Build a sub-config dataclass from a plain dict (checkpoint / Hydra) or keep it as it is."""
    return cls(**value) if isinstance(value, dict) else value


class WorldModel(nn.Module):
    kind: str = "abstract"
    #: ``rollout`` takes ``group`` (one observed context per group of action rows; ddpwm.planning.rollout)
    rollout_groups: bool = True

    def __init__(self, cfg: WorldModelConfig, encoder: nn.Module | None = None):
        super().__init__()
        self.cfg = cfg
        self.num_hist, self.action_dim, self.proprio_dim = cfg.num_hist, cfg.action_dim, cfg.proprio_dim
        self.visual_dim, self.token_dim = cfg.visual_dim, cfg.token_dim
        self.proprio_encoder = StepEmbedding(cfg.proprio_dim, cfg.proprio_emb_dim)
        self.action_encoder = StepEmbedding(cfg.action_dim, cfg.action_emb_dim)
        self.encoder = None
        if encoder is not None:
            self.attach_encoder(encoder)
        keep_out_of_state_dict(self, "encoder")

    # ---- observation -> latent -------------------------------------------------------------------------
    def attach_encoder(self, encoder: nn.Module) -> None:
        """Attach the frozen observation encoder used by ``encode`` (kept out of the state dict)."""
        if getattr(encoder, "embed_dim", self.visual_dim) != self.visual_dim:
            raise ValueError(f"encoder embed_dim {encoder.embed_dim} != model visual_dim {self.visual_dim}")
        if getattr(encoder, "num_patches", self.cfg.num_patches) != self.cfg.num_patches:
            raise ValueError(f"encoder num_patches {encoder.num_patches} != model num_patches {self.cfg.num_patches}")
        self.encoder = encoder

    def encode(self, visual: torch.Tensor, proprio: torch.Tensor) -> dict:
        """visual (B, T, 3, H, W) uint8|float in [0, 1], proprio (B, T, P) -> z dict."""
        if self.encoder is None:
            raise RuntimeError("no observation encoder attached: call attach_encoder(build_encoder(cfg)) first")
        B, T = visual.shape[:2]
        with torch.no_grad():
            tokens = self.encoder(visual.flatten(0, 1))  # (B*T, N, Dv)
        return self.encode_tokens(tokens.view(B, T, *tokens.shape[1:]), proprio)

    @property
    def compute_dtype(self) -> torch.dtype:
        """The dtype the model runs in (its parameters'; ``ddpwm.models.precision.inference_copy`` casts a copy)."""
        return self.action_encoder.proj.weight.dtype

    def encode_tokens(self, tokens: torch.Tensor, proprio: torch.Tensor) -> dict:
        """tokens (B, T, N, Dv) (e.g. from the feature cache), proprio (B, T, P) -> z dict (in ``compute_dtype``)."""
        dt = self.compute_dtype
        return {"visual": tokens.to(dt), "proprio": self.proprio_encoder(proprio.to(dt))}

    def tokens(self, z: dict, action: torch.Tensor) -> torch.Tensor:
        """z dict (B, T, ...), action (B, T, Da) -> tokens (B, T, N, Dv + Dp + Da_emb)."""
        dt = self.compute_dtype
        return tile_tokens(z["visual"].to(dt), z["proprio"].to(dt), self.action_encoder(action.to(dt)))

    def embed(self, visual: torch.Tensor, proprio: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """visual tokens (B, T, N, Dv), raw proprio (B, T, P), raw action (B, T, Da) -> tokens (B, T, N, D)."""
        return self.tokens(self.encode_tokens(visual, proprio), action)

    def split(self, tokens: torch.Tensor) -> dict:
        """tokens (B, ..., N, D) -> {"visual": (B, ..., N, Dv), "proprio": mean over patches (B, ..., Dp)}
        (with ``token_feedback``: patch 0's proprio dims)."""
        dv, dp = self.visual_dim, self.cfg.proprio_emb_dim
        pro = tokens[..., 0, dv : dv + dp] if self.cfg.token_feedback else tokens[..., dv : dv + dp].mean(dim=-2)
        return {"visual": tokens[..., :dv], "proprio": pro}

    # ---- dynamics ------------------------------------------------------------------------------------------
    def predict_next(self, tokens: torch.Tensor) -> dict:
        """tokens (B, h, N, D) of the history window -> next frame {"visual": (B, N, Dv), "proprio": (B, Dp)}."""
        raise NotImplementedError

    def predict(self, z: dict, action: torch.Tensor) -> dict:
        """z (B, h, ...) history, action (B, h, Da) one per history frame -> next frame dict (B, 1, ...)."""
        if action.shape[1] != z["visual"].shape[1]:
            raise ValueError(f"predict needs one action per history frame: z has {z['visual'].shape[1]} frames, "
                             f"action has {action.shape[1]}")
        h = min(self.num_hist, action.shape[1])
        window = {k: v[:, -h:] for k, v in z.items()}
        nxt = self.predict_next(self.tokens(window, action[:, -h:]))
        return {k: v.unsqueeze(1) for k, v in nxt.items() if k != "tokens"}

    def predict_next_grouped(self, shared: torch.Tensor | None, own: torch.Tensor, group: int) -> dict:
        """``predict_next`` of a window whose first frames are common to groups of rows: shared (G, P, N, D) the
        frames each group of ``group`` consecutive rows of own (G * group, Q, N, D) starts with (None: P = 0).
        This default rebuilds the full window; DDP-WM and the dense model compute the shared frames once."""
        if shared is not None:
            own = torch.cat([shared.repeat_interleave(group, dim=0), own], dim=1)
        return self.predict_next(own)

    def rollout(self, z0: dict, actions: torch.Tensor, hist_actions: torch.Tensor | None = None,
                group: int = 1) -> dict:
        """Open-loop rollout feeding predictions back, with a history window of num_hist frames.

        z0 (G, h, ...) observed frames; actions (G * group, H, Da) the actions from the last observed frame on;
        hist_actions (G, h - 1, Da) the actions between the observed frames (needed when h > 1).
        ``group``: every group of ``group`` consecutive action rows starts from the same observed frames (the
        candidates of one CEM problem); what does not depend on the candidates' actions is computed once per
        group (``predict_next_grouped``), the result is that of the rollout with z0 and hist_actions repeated.
        Returns the H predicted frames {"visual": (G * group, H, N, Dv), "proprio": (G * group, H, Dp)}.
        """
        G, h = z0["visual"].shape[:2]
        R, H = actions.shape[:2]
        if R != G * group:
            raise ValueError(f"rollout: {R} action rows for {G} observed contexts x group {group}")
        if h > 1 and (hist_actions is None or hist_actions.shape[:2] != (G, h - 1)):
            raise ValueError(f"rollout from {h} frames needs hist_actions ({G}, {h - 1}, Da), got "
                             f"{None if hist_actions is None else tuple(hist_actions.shape)}")
        dt = self.compute_dtype
        rep = (lambda t: t) if group == 1 else (lambda t: t.repeat_interleave(group, dim=0))
        vis, pro = z0["visual"].to(dt), z0["proprio"].to(dt)
        acts = actions.to(dt) if h == 1 else torch.cat([rep(hist_actions.to(dt)), actions.to(dt)], dim=1)
        act_emb = self.action_encoder(acts)  # (R, h - 1 + H, Da_emb), one call whatever the grouping
        if group == 1:  # every frame is a row's own
            shared, own = [], list(tile_tokens(vis, pro, act_emb[:, :h]).unbind(1))  # h x (R, N, D)
        else:  # the observed frames before the last carry known actions: common to the group
            shared = list(tile_tokens(vis[:, :-1], pro[:, :-1], act_emb[::group, : h - 1]).unbind(1))
            own = [tile_tokens(rep(vis[:, -1:]), rep(pro[:, -1:]), act_emb[:, h - 1 : h])[:, 0]]
        out_vis, out_pro = [], []
        for t in range(H):
            n = len(shared) + len(own)
            start = max(0, n - self.num_hist)  # the window: frames start .. n - 1
            win_shared = shared[start:]
            win_own = own[max(0, start - len(shared)) :]
            if win_shared:
                nxt = self.predict_next_grouped(torch.stack(win_shared, 1), torch.stack(win_own, 1), group)
            else:
                nxt = self.predict_next(torch.stack(win_own, 1))
            out_vis.append(nxt["visual"])
            out_pro.append(nxt["proprio"])
            if t + 1 < H:
                if "tokens" in nxt:  # token_feedback: the whole predicted frame, its action dims replaced
                    keep = nxt["tokens"][..., : self.visual_dim + self.cfg.proprio_emb_dim]
                    step = tile_tokens(keep[:, None], act_emb[:, n : n + 1])
                else:
                    step = tile_tokens(nxt["visual"][:, None], nxt["proprio"][:, None], act_emb[:, n : n + 1])
                own.append(step[:, 0])
        return {"visual": torch.stack(out_vis, 1), "proprio": torch.stack(out_pro, 1)}

"""The three training stages of DDP-WM (paper Appendix G), one LightningModule each.

1. ``LocalizerModule``: HistoryFusion + DynamicLocalizer (+ the action/proprio embeddings), trained jointly with
   BCE-with-logits (``pos_weight`` 10) on the (B, N, 4) sub-patch change labels.
2. ``PrimaryModule``: loads and freezes stage 1; trains the PrimaryPredictor with MSE on the foreground tokens
   (visual + proprio dims) selected by the frozen localizer.
3. ``LRMModule``: loads and freezes stages 1-2; trains the LowRankCorrection with MSE on the background tokens.

As the reference, every stage trains over every history length h = 1..num_hist of a window (``history=all``):
frames 0..h-1 (with their actions) predict frame h. The h sub-batches are concatenated into one batch, which
gives the gradient of the summed losses in one pass (the reference accumulates them one by one).
``history=last`` uses h = num_hist only.

Multi-step (rollout) training, stages primary and lrm (``rollout.steps=n``, default 1 = one step ahead with
teacher forcing, as the reference): each sub-batch is rolled out n steps on the model's own predictions, as at
planning time -- the predicted frame (visual + the foreground proprio, or the whole tokens with
``token_feedback``) is tiled with the next real action and appended to the history window (the last num_hist
frames), and the frozen fusion and localizer run on it, so the mask of step t is predicted from predicted frames.
Step t is scored against real frame h + t - 1 with the stage's own loss; the loss is the mean over the n steps
(``loss_step<t>`` logged beside it; ``fg_mse`` / ``bg_mse`` / the mask metrics stay those of step 1). The frame
fed back is the model this stage completes: the primary stage feeds back the naive-sparse frame (background
copied, the LRM is not trained yet), the lrm stage the full DDP-WM frame. Gradients flow through the whole
rollout (backpropagation through the fed-back frames and the frozen modules), so a step's error is trained
against what it does to the later steps; ``rollout.detach=true`` cuts the graph at each fed-back frame instead
(each step learns from its own inputs only; cheaper, no gradient through the frozen parts). A window then holds
num_hist + n frames: ``python train.py stage=all rollout.steps=n`` (train.yaml's ``rollout`` node, which the
primary and lrm stage configs pass to the module and to ``data.num_pred``).
"""

from __future__ import annotations

import logging
from typing import Any, ClassVar, Mapping

import torch
import torch.nn as nn
import torch.nn.functional as F

from ddpwm import checkpoints as ck
from ddpwm.models.ddpwm import DDPWM, STAGE_MODULES, DDPWMConfig, stage_prefixes
from ddpwm.models.embeddings import tile_tokens
from ddpwm.models.labels import subpatch_change_labels
from ddpwm.models.lrm import assemble
from ddpwm.models.primary import gather_tokens, sparse_size
from ddpwm.training.base import StageModule
from ddpwm.training.metrics import (check_proprio_weight, check_rollout_steps, mask_metrics, masked_mse,
                                    zscored_proprio_mse)

HISTORY_MODES = ("all", "last")
STEP_EMBEDDINGS = ("learned", "fixed")

log = logging.getLogger(__name__)


class DDPWMStageModule(StageModule):
    """Shared by the three DDP-WM stages: the model, the history windows, labels and mask metrics.

    Args (beyond ``StageModule``'s):
        history: "all" (every history length 1..num_hist, as the reference) or "last" (num_hist only).
        labels: ``{"mode": "pixel" | "feature", "threshold": float | None, "granularity": "subpatch" | "patch"}``
            for ``subpatch_change_labels`` ("patch": the patch-level localizer of Table 7).
        warm_start: a checkpoint of this stage or a later one (which holds this stage's modules, e.g. a zoo
            entry) whose trained modules (``stage_prefixes(stage)``) start this run instead of a fresh
            initialisation, e.g. to fine-tune a one-step primary with ``rollout.steps=3``; the frozen earlier
            stages still come from ``init_from`` (or the experiment's previous stage).
    """

    #: model parameters (prefixes) and model-config keys loaded from the previous stage
    loaded_prefixes: ClassVar[tuple[str, ...]] = ()
    loaded_model_keys: ClassVar[tuple[str, ...]] = ()

    def __init__(self, model: dict, encoder: dict, settings: dict, optimizer: dict, scheduler: dict | None = None,
                 init_from: str | None = None, experiment_dir: str | None = None, history: str = "all",
                 labels: dict | None = None, rollout_steps: int = 1, rollout_detach: bool = False,
                 warm_start: str | None = None, **stage_args: Any):
        if history not in HISTORY_MODES:
            raise ValueError(f"module.history must be one of {HISTORY_MODES}, got {history!r}")
        rollout_steps = check_rollout_steps(rollout_steps)
        if rollout_steps > 1 and self.stage == "localizer":
            raise ValueError("module.rollout_steps > 1 is for the primary and lrm stages: the localizer is trained on "
                             "real frames (its labels need them)")
        labels = dict({"mode": "pixel", "threshold": None, "granularity": "subpatch"}, **(labels or {}))
        rollout = {} if rollout_steps == 1 else {"rollout_steps": rollout_steps, "rollout_detach": bool(rollout_detach)}
        warm = {} if not warm_start else {"warm_start": str(warm_start)}
        super().__init__(model, encoder, settings, optimizer, scheduler, init_from, experiment_dir,
                         history=history, labels=labels, **rollout, **warm, **stage_args)
        self.rollout_steps, self.rollout_detach = rollout_steps, bool(rollout_detach)
        cfg = self.model_config("ddpwm", "DDP-WM")
        self.model = DDPWM(DDPWMConfig(**{**cfg, **self.model_sizes()}))
        self.hparams["model"] = {"kind": "ddpwm", **self.model.cfg.to_dict()}
        if self.loaded_prefixes:
            self.load_previous(self.loaded_prefixes, self.loaded_model_keys)
        if warm_start:
            self.load_warm_start(str(warm_start))
        self.freeze_all_but_trainable()
        self.train_mask_metrics = mask_metrics("train/")
        self.val_mask_metrics = mask_metrics("val/")

    def load_warm_start(self, path: str) -> None:
        """Start this stage's modules from ``path``, a checkpoint of this stage or a later one with the same
        encoder, data settings and model architecture but for the frozen earlier stages' and, for the primary and
        lrm stages, the history length (refused otherwise); settings that do not change the weights
        (``checkpoints.NON_ARCH_KEYS``, e.g. the LRM's residual base) may differ, and are logged.
        Warns when its frozen earlier stages differ from the ones loaded here: its modules were then trained on
        another localizer's masks or another primary's foreground."""
        ckpt = ck.read_checkpoint(path, "warm_start=")
        meta = ckpt["hyper_parameters"]
        # the frozen earlier stages come from init_from: their sub-configs (e.g. a narrower localizer) may differ
        frozen = {k for k in self.loaded_model_keys if isinstance(self.hparams.model.get(k), Mapping)}
        # the primary's and the LRM's weights do not depend on the history length (the fusion, which does, is the
        # localizer stage's): they may start from a model trained at another num_hist
        across = {"num_hist"} if self.stage in ("primary", "lrm") else set()
        data = {k: meta["data"].get(k) if k in across else v for k, v in self.settings.items()}
        own = {k: v for k, v in self.hparams.model.items() if k not in frozen | across}
        stage = meta["stage"] if ck.holds_stage(meta.get("stage"), self.stage) else self.stage
        ck.check_compatible(path, meta, stage=stage, data=data, encoder_key=self.hparams.encoder["cache_key"], model=own)
        # what is left to differ is in NON_ARCH_KEYS (e.g. the LRM's residual base): the same weights, used otherwise
        changed = ck.differing_settings({k: meta["model"].get(k) for k in own}, own, prefix="model.")
        if changed:
            log.info("warm_start %s, settings that do not change its weights: %s", path, "; ".join(changed))
        if meta["data"].get("num_hist") != self.settings["num_hist"]:
            log.info("warm_start %s was trained at num_hist %s, this run has %s", path, meta["data"].get("num_hist"),
                     self.settings["num_hist"])
        ck.load_parts(self.model, ckpt, stage_prefixes(self.stage), path)
        state = ck.model_state(ckpt)
        differ = sorted({k.split(".")[0] for k, v in self.model.state_dict().items()
                         if k.startswith(self.loaded_prefixes)
                         and (k not in state or state[k].shape != v.shape or not torch.equal(state[k], v))})
        if differ:
            log.warning("warm_start %s was trained with other %s than the ones loaded from %s", path,
                        ", ".join(differ), self.previous_path)
        log.info("Warm start of %s from %s", ", ".join(STAGE_MODULES[self.stage]), path)

    # ---- windows -------------------------------------------------------------------------------------------
    def history_lengths(self) -> list[int]:
        H = self.settings["num_hist"]
        return list(range(1, H + 1)) if self.hparams.history == "all" else [H]

    def windows(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The sub-batches of every history length, concatenated (M = len(history_lengths) * B).

        Returns fused (M, N, D) current frames after Eq. 1, current (M, N, D) their tokens before fusion,
        target (M, N, Dv + Dp) the next frames' visual + proprio-embedding dims, labels (M, N, 4) or None.
        """
        visual, proprio, action = self.inputs(batch)
        H, n = self.settings["num_hist"], self.rollout_steps
        if visual.shape[1] < H + n:
            raise ValueError(f"stage {self.stage!r} needs windows of num_hist + rollout_steps = {H + n} frames, "
                             f"got {visual.shape[1]} (data.num_pred must be >= module.rollout_steps = {n})")
        tokens = self.model.embed(visual[:, :H], proprio[:, :H], action[:, :H])  # (B, H, N, D)
        with torch.no_grad():  # targets: the next frames' tokens without the action dims
            target = tile_tokens(visual[:, 1 : H + 1], self.model.proprio_encoder(proprio[:, 1 : H + 1]))
        hs = self.history_lengths()
        fused = torch.cat([self.model.fuse(tokens[:, :h]) for h in hs])  # (M, N, D)
        w = {
            "fused": fused,
            "current": torch.cat([tokens[:, h - 1] for h in hs]),  # (M, N, D)
            "target": torch.cat([target[:, h - 1] for h in hs]),  # (M, N, Dv + Dp)
            "labels": self.change_labels(batch, visual, hs),
        }
        if n > 1:  # what the later rollout steps need
            w["inputs"] = (visual, proprio, action)
            w["tokens"] = tokens
        return w

    # ---- multi-step (rollout) training ---------------------------------------------------------------------
    def predict_step(self, w: dict[str, torch.Tensor]) -> dict[str, Any]:
        """One model step of the stage on windows ``w`` (see :meth:`windows`) -> ``{"loss", "logs", "mask",
        "next": (M, N, D) the predicted next frame, "fg", "is_fg"}`` (``next`` only needed for a rollout)."""
        raise NotImplementedError

    def shared_step(self, batch, split):
        w = self.windows(batch)
        out = self.predict_step(w)
        logs, loss = dict(out["logs"]), out["loss"]
        if self.rollout_steps > 1:
            steps = [loss] + self.rollout_losses(w, out)
            loss = torch.stack(steps).mean()
            logs.update({f"loss_step{t}": v for t, v in enumerate(steps, 1)}, loss=loss)
        B = batch["action"].shape[0]
        self.log_metrics(split, logs, B)
        self.log_mask(split, out["mask"], w["labels"], B)
        return loss

    def rollout_losses(self, w: dict[str, torch.Tensor], first: dict[str, Any]) -> list[torch.Tensor]:
        """The losses of rollout steps 2..n: each sub-batch of history length h continues from its real frames
        0..h-1 with the frames predicted so far (the module docstring)."""
        visual, proprio, action = w["inputs"]
        H, hs = self.settings["num_hist"], self.history_lengths()
        B = visual.shape[0]
        model, dv, dp = self.model, self.model.visual_dim, self.model.cfg.proprio_emb_dim
        with torch.no_grad():  # frozen embeddings: the real frames' actions and the targets
            act_emb = model.action_encoder(action)  # (B, T - 1, Da_emb)
            targets = tile_tokens(visual, model.proprio_encoder(proprio))  # (B, T, N, Dv + Dp)
        frames = [list(w["tokens"][:, :h].unbind(1)) for h in hs]  # per h: h x (B, N, D) real frames
        out, losses = first, []
        for t in range(1, self.rollout_steps):
            nxt = out["next"].detach() if self.rollout_detach else out["next"]  # (M, N, D)
            if model.cfg.token_feedback:  # the whole predicted frame fed back, its action dims replaced
                keep = nxt[..., : dv + dp]
            else:  # its visual tokens and the primary's proprio (DDPWM.predict_next)
                fg = out["fg"].detach() if self.rollout_detach else out["fg"]
                pro = model.foreground_proprio(fg, out["is_fg"], w["current"])  # (M, Dp)
                keep = tile_tokens(nxt[:, None, :, :dv], pro[:, None])[:, 0]  # (M, N, Dv + Dp)
            for i, h in enumerate(hs):  # frame h + t - 1 (predicted) with its real action appended
                step = tile_tokens(keep[i * B : (i + 1) * B, None], act_emb[:, h + t - 1 : h + t])[:, 0]
                frames[i].append(step)
            windows = [torch.stack(f[-H:], 1) for f in frames]  # per h: (B, <= H, N, D)
            w = {"fused": torch.cat([model.fuse(x) for x in windows]),
                 "current": torch.cat([x[:, -1] for x in windows]),
                 "target": torch.cat([targets[:, h + t] for h in hs]),
                 "labels": None}
            out = self.predict_step(w)
            losses.append(out["loss"])
        return losses

    def change_labels(self, batch, visual: torch.Tensor, hs: list[int]) -> torch.Tensor | None:
        """Ground-truth sub-patch labels (M, N, 4) of frame h-1 -> h for each h (None without images in
        pixel mode, where only the localizer stage needs them and fails with a message)."""
        mode, thr = self.hparams.labels["mode"], self.hparams.labels["threshold"]
        grid = self.model.cfg.grid
        if mode == "pixel":
            if "visual" not in batch:
                if self.stage == "localizer":
                    raise KeyError("labels.mode=pixel needs batch['visual']: with the feature cache set "
                                   "data.return_visual=true, or use module.labels.mode=feature")
                return None
            images = batch["visual"]
            prev = torch.cat([images[:, h - 1] for h in hs])
            nxt = torch.cat([images[:, h] for h in hs])
            return subpatch_change_labels(prev, nxt, grid, "pixel", thr, image_size=self.settings["image_size"],
                                          granularity=self.hparams.labels.get("granularity", "subpatch"))
        prev = torch.cat([visual[:, h - 1] for h in hs])
        nxt = torch.cat([visual[:, h] for h in hs])
        return subpatch_change_labels(prev, nxt, grid, "feature", thr)

    def log_mask(self, split: str, mask: torch.Tensor, labels: torch.Tensor | None, batch_size: int) -> None:
        """Mask IoU / precision / recall / F1 (epoch-accumulated) and the changed-token counts."""
        counts = mask.sum(1)  # (M,) flagged patches per sample
        k = sparse_size(counts, self.model.cfg.primary.k_min, mask.shape[1])
        values = {"changed": counts.float().mean(), "k": torch.tensor(float(k))}
        if labels is not None:
            truth = labels.amax(-1) > 0  # (M, N) a patch is changed if any sub-patch is
            values["label_changed"] = truth.sum(1).float().mean()
            metrics = getattr(self, f"{split}_mask_metrics")
            metrics.update(mask.flatten().long(), truth.flatten().long())
            self.log_dict(metrics, on_step=False, on_epoch=True, batch_size=batch_size)
        self.log_metrics(split, values, batch_size)

    def foreground(self, fused: torch.Tensor):
        """The frozen localizer's mask and the adaptive-size selection: mask (M, N), idx / is_fg (M, k)."""
        logits = self.model.localize(fused)
        mask = self.model.mask(logits)
        return mask, *self.model.select(mask)


class LocalizerModule(DDPWMStageModule):
    """Stage 1: fusion + localizer + action/proprio embeddings, BCE-with-logits with ``pos_weight``.

    ``embeddings``: "learned" (the reference) trains the action and proprio embeddings with the localizer's loss
    alone, which keeps what decides *where* the frame changes and may shrink the other directions towards zero;
    every later stage reads the action and predicts the next proprio through these frozen maps (and the planner's
    z-scored proprio cost inverts the proprio one). "fixed" sets both to random maps with orthonormal columns
    (seeded by ``seed``) and does not train them: well conditioned, they pass every direction of the action and
    the proprio on to the stages after.
    """

    stage = "localizer"

    def __init__(self, *args, pos_weight: float = 10.0, embeddings: str = "learned", seed: int = 0, **kwargs):
        if embeddings not in STEP_EMBEDDINGS:
            raise ValueError(f"module.embeddings must be one of {STEP_EMBEDDINGS}, got {embeddings!r}")
        fixed = {"embeddings": "fixed", "seed": int(seed)} if embeddings == "fixed" else {}
        super().__init__(*args, pos_weight=pos_weight, **fixed, **kwargs)
        self.register_buffer("pos_weight", torch.tensor(float(pos_weight)), persistent=False)
        if fixed:  # after any warm start, which loads the embeddings these replace
            gen = torch.Generator().manual_seed(int(seed))
            for emb in self.step_embeddings():
                emb.make_orthogonal_(gen)

    def step_embeddings(self) -> tuple[nn.Module, ...]:
        return self.model.proprio_encoder, self.model.action_encoder

    def trainable_modules(self) -> list[nn.Module]:
        mods = self.model.stage_modules("localizer")
        fixed = self.step_embeddings() if self.hparams.get("embeddings") == "fixed" else ()
        # with num_hist = 1 there is no history to fuse (z'_t = z_t): the fusion layer gets no gradient
        return [m for m in mods if not (m is self.model.fusion and self.settings["num_hist"] == 1)
                and not any(m is e for e in fixed)]

    def shared_step(self, batch, split):
        w = self.windows(batch)
        logits = self.model.localize(w["fused"])  # (M, N, 4)
        loss = F.binary_cross_entropy_with_logits(logits, w["labels"], pos_weight=self.pos_weight)
        B = batch["action"].shape[0]
        self.log_metrics(split, {"loss": loss, "bce": loss}, B)
        self.log_mask(split, self.model.mask(logits.detach()), w["labels"], B)
        return loss


class PrimaryModule(DDPWMStageModule):
    """Stage 2: the sparse primary predictor on the frozen localizer's foreground; MSE on foreground tokens.

    ``proprio_weight`` (0 = the reference's loss): adds that weight times the MSE between the predicted proprio
    (``DDPWM.foreground_proprio``) and the true one, both inverted to z-scored units (``StepEmbedding.invert``).
    The proprio embedding is trained in stage 1 by the localizer's loss alone, so its scale is arbitrary: in the
    token MSE its 10 of the tokens' dims weigh by that scale, and a map that shrank leaves the proprio unlearnt.
    """

    stage = "primary"
    loaded_prefixes = stage_prefixes("localizer")
    loaded_model_keys = ("fusion", "localizer", "proprio_emb_dim", "action_emb_dim")

    def __init__(self, *args: Any, proprio_weight: float = 0.0, **kwargs: Any):
        proprio_weight = check_proprio_weight(proprio_weight)
        extra = {"proprio_weight": proprio_weight} if proprio_weight else {}
        super().__init__(*args, **extra, **kwargs)
        self.proprio_weight = proprio_weight

    def trainable_modules(self) -> list[nn.Module]:
        return self.model.stage_modules("primary")

    def windows(self, batch):
        with torch.no_grad():  # stage 1 is frozen
            return super().windows(batch)

    def predict_step(self, w):
        with torch.no_grad():  # stage 1 is frozen (and its mask is discrete)
            mask, idx, is_fg = self.foreground(w["fused"])
        fg = self.model.primary(w["fused"], idx, is_fg)  # (M, k, D)
        d = w["target"].shape[-1]  # visual + proprio dims
        fg_mse = masked_mse(fg[..., :d], gather_tokens(w["target"], idx), is_fg)
        logs, loss = {"fg_mse": fg_mse}, fg_mse
        if self.proprio_weight:
            dv, dp = self.model.visual_dim, self.model.cfg.proprio_emb_dim
            pred = self.model.foreground_proprio(fg, is_fg, w["current"])  # (M, Dp)
            true = w["target"][:, 0, dv : dv + dp]  # (M, Dp): every patch carries its frame's proprio embedding
            logs["proprio_mse"] = zscored_proprio_mse(self.model.proprio_encoder, pred, true)
            loss = loss + self.proprio_weight * logs["proprio_mse"]
        with torch.no_grad():  # the naive-sparse frame: background copied from the current frame
            nxt = assemble(w["current"], fg, idx, is_fg)[..., :d]
            bg = masked_mse(nxt, w["target"], ~mask)
            frame = F.mse_loss(nxt, w["target"])
        out = {"loss": loss, "logs": {"loss": loss, **logs, "bg_mse": bg, "frame_mse": frame}, "mask": mask,
               "fg": fg, "is_fg": is_fg}
        if self.rollout_steps > 1:  # the frame fed back, in the graph: the naive-sparse one
            out["next"] = assemble(w["current"], fg, idx, is_fg)
        return out


class LRMModule(DDPWMStageModule):
    """Stage 3: the low-rank correction of the background from the frozen stages 1-2; MSE on background tokens."""

    stage = "lrm"
    loaded_prefixes = stage_prefixes("localizer", "primary")
    loaded_model_keys = ("fusion", "localizer", "primary", "proprio_emb_dim", "action_emb_dim")

    def trainable_modules(self) -> list[nn.Module]:
        return self.model.stage_modules("lrm")

    def windows(self, batch):
        with torch.no_grad():  # stages 1-2 are frozen
            return super().windows(batch)

    def predict_step(self, w):
        with torch.no_grad():  # the frozen localizer's discrete mask
            mask, idx, is_fg = self.foreground(w["fused"])
        # frozen too; outside no_grad so that a rollout's gradient reaches the earlier steps through it (on the
        # real frames of step 1 nothing requires grad and no graph is built)
        fg = self.model.primary(w["fused"], idx, is_fg)  # (M, k, D)
        nxt = self.model.correct_background(w["fused"], fg, idx, is_fg, w["current"])  # (M, N, D)
        d = w["target"].shape[-1]
        loss = masked_mse(nxt[..., :d], w["target"], ~mask)
        with torch.no_grad():
            copy = masked_mse(w["current"][..., :d], w["target"], ~mask)  # naive sparse: background copied
            fg_mse = masked_mse(fg[..., :d], gather_tokens(w["target"], idx), is_fg)
            frame = F.mse_loss(nxt[..., :d], w["target"])
        logs = {"loss": loss, "bg_mse": loss, "bg_mse_copy": copy, "fg_mse": fg_mse, "frame_mse": frame}
        return {"loss": loss, "logs": logs, "mask": mask, "next": nxt, "fg": fg, "is_fg": is_fg}

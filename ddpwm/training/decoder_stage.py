"""The pixel decoder's training stage: patch tokens -> image, on detached frozen features (as DINO-WM).

Loss: MSE to the frame in [-1, 1] units, plus ``latent_weight`` x the latent loss. DINO-WM's decoder is a VQ-VAE
with quantisation off, whose latent (commitment) loss is then zero; here the optional latent loss is feature
consistency instead: MSE between the frozen encoder's tokens of the decoded image and the input tokens, so the
decoder keeps what the encoder sees (0 by default = DINO-WM).
"""

from __future__ import annotations

import torch.nn as nn
import torch.nn.functional as F

from ddpwm.models.decoder import Decoder, DecoderConfig, images_to_target
from ddpwm.training.base import StageModule


class DecoderModule(StageModule):
    stage = "decoder"

    def __init__(self, model: dict, encoder: dict, settings: dict, optimizer: dict, scheduler: dict | None = None,
                 init_from: str | None = None, experiment_dir: str | None = None, latent_weight: float = 0.0,
                 lr: float | None = None):
        super().__init__(model, encoder, settings, optimizer, scheduler, init_from, experiment_dir, lr=lr,
                         latent_weight=latent_weight)
        cfg = self.model_config("decoder", "the pixel decoder")
        self.model = Decoder(DecoderConfig(**{**cfg, "in_dim": int(self.encoder_module.embed_dim)}))
        self.hparams["model"] = {"kind": "decoder", **self.model.cfg.to_dict()}
        self.freeze_all_but_trainable()

    def trainable_modules(self) -> list[nn.Module]:
        return [self.model]

    def shared_step(self, batch, split):
        if "visual" not in batch:
            raise KeyError("stage 'decoder' needs batch['visual']: with the feature cache set data.return_visual=true")
        visual, _, _ = self.inputs(batch)
        tokens = visual.flatten(0, 1).detach()  # (B*T, N, Dv): frozen features, no gradient to the encoder side
        size = self.model.output_size(int(round(tokens.shape[1] ** 0.5)))
        decoded = self.model(tokens)  # (B*T, 3, size, size) in [-1, 1] units
        target = images_to_target(batch["visual"].flatten(0, 1), size)
        rec = F.mse_loss(decoded, target)
        values = {"recon_mse": rec}
        loss = rec
        if self.hparams.latent_weight > 0:
            # the encoder takes [0, 1] images; gradients flow through the frozen encoder into the decoder only
            again = self.encoder_module.features(self.encoder_module.preprocess((decoded.clamp(-1, 1) + 1) / 2))
            latent = F.mse_loss(again.float(), tokens)
            values["latent_mse"] = latent
            loss = rec + self.hparams.latent_weight * latent
        values["loss"] = loss
        self.log_metrics(split, values, batch["visual"].shape[0])
        return loss

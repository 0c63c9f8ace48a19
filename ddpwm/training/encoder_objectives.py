"""The pretraining terms that make the encoder represent what the agent does not control.

:mod:`ddpwm.training.encoder_module` combines them with its temporal-contrastive, inverse-dynamics and sparsity
terms; each is switched on by its weight there. Two families, both self-supervised (frames and actions only):

* ``jepa`` -- action-conditioned latent prediction (JEPA; PLDM, LeWM): a small predictor maps the online
  encoder's tokens of frame t and the action between t and t+1 to the tokens of frame t+1, rolled out on its own
  predictions for up to ``horizon`` steps; the targets are the tokens of an exponential-moving-average copy of
  the encoder (no gradient). To predict where the T block or the rope goes after a push, the tokens must hold
  its pose -- the inverse-dynamics term only needs the agent's. A JEPA alone can collapse (constant tokens
  predict themselves), so it comes with
* ``vc`` -- variance-covariance regularisation (VICReg) of the online tokens: at every patch position the
  standard deviation of each channel over the batch's frames is held above ``target_std`` (a hinge), and the
  channels' covariance is pushed towards diagonal. Per position, not over all tokens: the position embedding
  alone would otherwise satisfy the variance term.
* ``recon`` -- pixel reconstruction: a linear readout of each patch token reproduces that patch's pixels. Whatever
  is visible in a patch (an unactuated object included) must then be linearly present in its token, and the
  token distance is at least the readout's pixel distance. With ``blur_sigma`` > 0 the readout also reproduces
  the patch's mean colour in a Gaussian-blurred copy of the frame: the target is then the token of the blurred
  pixel encoder (:class:`~ddpwm.models.encoders.pixels.PixelPatchEncoder`, the same weighting), whose cost keeps
  falling as an object approaches its goal after raw pixels stop overlapping.
"""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import nn

from ddpwm.models.encoders.pixels import PixelPatchEncoder


class LatentPredictor(nn.Module):
    """Action-conditioned next-token predictor of the ``jepa`` term: (B, N, D) tokens, (B, A) action -> (B, N, D).

    The action is embedded once and added to every token (DINO-WM tiles it onto every patch the same way), then
    ``depth`` pre-LN transformer layers over the frame's patches predict the change of each token: a residual
    predictor, so an untrained one predicts "nothing moves"."""

    def __init__(self, embed_dim: int, action_dim: int, depth: int = 2, num_heads: int = 4, mlp_ratio: float = 2.0):
        super().__init__()
        self.action_embed = nn.Linear(action_dim, embed_dim)
        layer = nn.TransformerEncoderLayer(
            embed_dim, num_heads, dim_feedforward=int(embed_dim * mlp_ratio), dropout=0.0,
            activation="gelu", batch_first=True, norm_first=True,
        )
        self.blocks = nn.TransformerEncoder(layer, depth, enable_nested_tensor=False)
        self.out = nn.Linear(embed_dim, embed_dim)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, z: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        h = z + self.action_embed(action)[:, None]  # (B, N, D)
        return z + self.out(self.blocks(h))  # (B, N, D)


def ema_copy(module: nn.Module) -> nn.Module:
    """A frozen copy of ``module`` to serve as the EMA target (no gradients, eval mode)."""
    target = copy.deepcopy(module)
    for p in target.parameters():
        p.requires_grad_(False)
    return target.eval()


@torch.no_grad()
def ema_update(target: nn.Module, online: nn.Module, momentum: float) -> None:
    """``target <- momentum * target + (1 - momentum) * online``, parameter by parameter."""
    for t, o in zip(target.parameters(), online.parameters(), strict=True):
        t.lerp_(o.detach(), 1.0 - momentum)


def jepa_loss(
    predictor: LatentPredictor, z: torch.Tensor, target: torch.Tensor, action: torch.Tensor, horizon: int
) -> torch.Tensor:
    """Multi-step latent prediction: from every frame t of the windows, roll the predictor out on its own
    predictions for up to ``horizon`` steps with the recorded actions and score each predicted frame against the
    target tokens of that frame (mean squared error per channel, averaged over every (start, step) pair).

    z: online tokens (B, T, N, D); target: EMA tokens (B, T, N, D), no gradient; action: (B, T-1, A)."""
    B, T = z.shape[:2]
    if T < 2:
        raise ValueError(f"jepa objective needs windows of >= 2 frames, got T={T}")
    if action.shape[:2] != (B, T - 1):
        raise ValueError(f"jepa: {T} frames need actions of shape (B, {T - 1}, A), got {tuple(action.shape)}")
    losses = []
    pred = z[:, : T - 1]  # (B, T-1, N, D): each frame a start
    for step in range(1, min(horizon, T - 1) + 1):
        starts = T - step  # the starts that still have a frame `step` ahead
        pred = pred[:, :starts]
        a = action[:, step - 1 : step - 1 + starts]  # (B, starts, A): the action out of frame start + step - 1
        pred = predictor(pred.flatten(0, 1), a.flatten(0, 1)).unflatten(0, (B, starts))  # (B, starts, N, D)
        losses.append(F.mse_loss(pred, target[:, step : step + starts]))
    return torch.stack(losses).mean()


def vc_loss(z: torch.Tensor, target_std: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """VICReg's variance and covariance terms, per patch position: tokens (M, N, D) -> (variance, covariance).

    variance: mean over positions and channels of relu(target_std - std over the M frames);
    covariance: the squared off-diagonal entries of the channels' covariance (frames and positions pooled after
    removing each position's mean), summed and divided by D."""
    M, N, D = z.shape
    if M < 2:
        raise ValueError(f"vc regulariser needs >= 2 frames in a batch, got {M}")
    centred = z - z.mean(0, keepdim=True)  # (M, N, D)
    std = (centred.pow(2).sum(0) / (M - 1) + 1e-4).sqrt()  # (N, D)
    variance = F.relu(target_std - std).mean()
    flat = centred.reshape(M * N, D)
    cov = flat.T @ flat / (M * N - 1)  # (D, D)
    off = cov - torch.diag(torch.diagonal(cov))
    return variance, off.pow(2).sum() / D


class PatchPixelDecoder(nn.Module):
    """Linear readout of the ``recon`` term: each patch token (B, N, D) -> that patch's pixel-encoder token
    (B, N, 3*p*p, + 3 with a blurred copy). ``target`` is that parameter-free pixel encoder, which makes the
    targets from the frames."""

    def __init__(self, embed_dim: int, image_size: int, patch_size: int, blur_sigma: float = 0.0,
                 blur_weight: float = 1.0):
        super().__init__()
        self.target = PixelPatchEncoder(image_size, patch_size, blur_sigma=blur_sigma, blur_weight=blur_weight)
        self.proj = nn.Linear(embed_dim, self.target.embed_dim)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.proj(z)  # (B, N, 3*p*p [+ 3])


def recon_loss(decoder: PatchPixelDecoder, z: torch.Tensor, images: torch.Tensor) -> torch.Tensor:
    """Mean squared error of the linear readout against the pixel encoder's tokens: tokens (M, N, D), frames
    (M, 3, H, W) -> scalar."""
    with torch.no_grad():
        target = decoder.target(images)  # (M, N, 3*p*p [+ 3]), [-1, 1] pixels
    return F.mse_loss(decoder(z), target)

"""ddpwm.training: one LightningModule per training stage, chained through the self-describing checkpoints of
:mod:`ddpwm.checkpoints`.

Stages: ``LocalizerModule`` (fusion + localizer), ``PrimaryModule``, ``LRMModule`` (DDP-WM, Appendix G),
``DenseModule`` (the DINO-WM baseline) and ``DecoderModule`` (pixel decoder); ``EncoderPretrainModule``
(:mod:`.encoder_module`) pretrains the self-supervised encoder. ``checkpointing`` is the Lightning glue that
writes the checkpoints (``last.ckpt`` every epoch and on SIGTERM, atomic writes).
"""

from ddpwm.training.ddpwm_stages import LocalizerModule, LRMModule, PrimaryModule
from ddpwm.training.decoder_stage import DecoderModule
from ddpwm.training.dense_stage import DenseModule

__all__ = ["DecoderModule", "DenseModule", "LRMModule", "LocalizerModule", "PrimaryModule"]

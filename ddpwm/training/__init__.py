"""ddpwm.training: one LightningModule per training stage and the self-describing checkpoints that chain them.

Stages: ``LocalizerModule`` (fusion + localizer), ``PrimaryModule``, ``LRMModule`` (DDP-WM, Appendix G),
``DenseModule`` (the DINO-WM baseline) and ``DecoderModule`` (pixel decoder). ``load_world_model(path)`` rebuilds a
plannable world model from a checkpoint alone.
"""

from ddpwm.training.checkpoints import CheckpointError, load_world_model
from ddpwm.training.ddpwm_stages import LocalizerModule, LRMModule, PrimaryModule
from ddpwm.training.decoder_stage import DecoderModule
from ddpwm.training.dense_stage import DenseModule

__all__ = ["CheckpointError", "DecoderModule", "DenseModule", "LRMModule", "LocalizerModule", "PrimaryModule",
           "load_world_model"]

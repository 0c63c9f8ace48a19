"""ddpwm.models: observation encoders, DDP-WM (fusion, localizer, primary, LRM), naive sparse and dense world
models behind one ``WorldModel`` interface, change labels and the pixel decoder. Plain torch."""

from ddpwm.models.ddpwm import DDPWM, DDPWMConfig
from ddpwm.models.decoder import Decoder, DecoderConfig, images_to_target, to_uint8
from ddpwm.models.dense import DenseConfig, DenseWM
from ddpwm.models.history_fusion import FusionConfig, HistoryFusion
from ddpwm.models.labels import subpatch_change_labels, subpatch_change_magnitude
from ddpwm.models.localizer import DynamicLocalizer, LocalizerConfig, mask_from_logits
from ddpwm.models.lrm import LowRankCorrection, LRMConfig, assemble
from ddpwm.models.primary import (PrimaryConfig, PrimaryPredictor, gather_tokens, scatter_tokens, select_sparse,
                                  sparse_size)
from ddpwm.models.presets import PAPER_TASKS, build_world_model, paper_config
from ddpwm.models.world_model import WorldModel, WorldModelConfig

__all__ = [
    "DDPWM", "DDPWMConfig", "DenseConfig", "DenseWM", "FusionConfig", "HistoryFusion", "DynamicLocalizer",
    "LocalizerConfig", "LowRankCorrection", "LRMConfig", "PrimaryConfig", "PrimaryPredictor", "WorldModel",
    "WorldModelConfig", "assemble", "gather_tokens", "mask_from_logits", "scatter_tokens", "select_sparse",
    "sparse_size", "subpatch_change_labels", "subpatch_change_magnitude", "PAPER_TASKS", "build_world_model",
    "paper_config",
    "Decoder", "DecoderConfig", "images_to_target", "to_uint8",
]

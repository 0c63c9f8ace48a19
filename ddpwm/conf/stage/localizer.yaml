# @package _global_
# DDP-WM training stage 1 (localizer): HistoryFusion + DynamicLocalizer (+ the action/proprio embeddings),
# trained jointly with BCE-with-logits (pos_weight 10) on the (B, N, 4) sub-patch change labels, over every
# history length 1..num_hist.
stage:
  name: localizer
  monitor: val/loss
module:
  _target_: ddpwm.training.LocalizerModule
  warm_start: ${warm_start}          # train.yaml's: a checkpoint of this stage to fine-tune from
  history: all            # all: h = 1..num_hist per window (reference); last: h = num_hist only
  labels: {mode: pixel, threshold: null, granularity: subpatch}   # pixel (0.1) from the frames, or feature (45) from the tokens;
  # granularity=patch trains the patch-level localizer of Table 7 (the baseline of python -m ddpwm.analysis.mask_quality)
  pos_weight: 10.0
  # learned (reference): the localizer's loss trains the action and proprio embeddings; fixed: seeded random maps
  # with orthonormal columns, not trained, so the later stages read every direction of the action and proprio
  embeddings: learned
  seed: ${seed}
data:
  num_pred: 1
  return_visual: true     # pixel labels need the frames, also with the feature cache

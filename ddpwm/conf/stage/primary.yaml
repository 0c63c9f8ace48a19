# @package _global_
# DDP-WM training stage 2 (primary): loads and freezes the localizer stage (init_from or the best localizer
# checkpoint of this experiment); trains the sparse PrimaryPredictor with MSE on the foreground tokens (visual +
# proprio dims).
stage:
  name: primary
  monitor: val/loss
module:
  _target_: ddpwm.training.PrimaryModule
  history: all
  labels: {mode: pixel, threshold: null}   # only for the mask metrics (when frames are in the batch)
data:
  num_pred: 1

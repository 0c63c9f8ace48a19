# @package _global_
# Stage 2 of DDP-WM: loads and freezes stage 1 (init_from or the best localizer checkpoint of this experiment);
# trains the sparse PrimaryPredictor with MSE on the foreground tokens (visual + proprio dims).
stage:
  name: primary
  monitor: val/loss
module:
  _target_: ddpwm.training.PrimaryModule
  history: all
  labels: {mode: pixel, threshold: null}   # only for the mask metrics (when frames are in the batch)
data:
  num_pred: 1

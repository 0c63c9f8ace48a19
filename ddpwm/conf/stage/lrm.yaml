# @package _global_
# Stage 3 of DDP-WM: loads and freezes stages 1-2 (init_from or the best primary checkpoint of this experiment);
# trains the LowRankCorrection with MSE on the background tokens. Its checkpoint is the full DDP-WM for plan.py.
stage:
  name: lrm
  monitor: val/loss
module:
  _target_: ddpwm.training.LRMModule
  history: all
  labels: {mode: pixel, threshold: null}
data:
  num_pred: 1

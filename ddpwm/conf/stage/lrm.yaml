# @package _global_
# DDP-WM training stage 3 (lrm): loads and freezes the localizer and primary stages (init_from or the best
# primary checkpoint of this experiment); trains the LowRankCorrection with MSE on the background tokens. Its
# checkpoint is the full DDP-WM for plan.py.
stage:
  name: lrm
  monitor: val/loss
module:
  _target_: ddpwm.training.LRMModule
  warm_start: ${warm_start}          # train.yaml's: a checkpoint of this stage to fine-tune from
  history: all
  labels: {mode: pixel, threshold: null}
  rollout_steps: ${rollout.steps}     # train.yaml's rollout: 1 = one step ahead (teacher forcing)
  rollout_detach: ${rollout.detach}
data:
  num_pred: ${rollout.steps}          # windows of num_hist + rollout.steps frames

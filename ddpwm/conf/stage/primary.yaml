# @package _global_
# DDP-WM training stage 2 (primary): loads and freezes the localizer stage (init_from or the best localizer
# checkpoint of this experiment); trains the sparse PrimaryPredictor with MSE on the foreground tokens (visual +
# proprio dims).
stage:
  name: primary
  monitor: val/loss
module:
  _target_: ddpwm.training.PrimaryModule
  warm_start: ${warm_start}          # train.yaml's: a checkpoint of this stage to fine-tune from
  history: all
  labels: {mode: pixel, threshold: null}   # only for the mask metrics (when frames are in the batch)
  rollout_steps: ${rollout.steps}     # train.yaml's rollout: 1 = one step ahead (teacher forcing)
  rollout_detach: ${rollout.detach}
  proprio_weight: 0.0                 # + this x MSE of the predicted proprio in z-scored units (0: the reference's loss)
data:
  num_pred: ${rollout.steps}          # windows of num_hist + rollout.steps frames

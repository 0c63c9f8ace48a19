# @package _global_
# The DINO-WM dense baseline: frame-causal ViT over num_hist x N tokens, teacher forcing, MSE on all channels
# but the action's. Its checkpoint plans as model kind "dense".
stage:
  name: dense
  monitor: val/loss
module:
  _target_: ddpwm.training.DenseModule
  model: ${model.dense}
  lr: ${lr.dense}          # null: optimizer.lr (DINO-WM: 5e-4, train.yaml)
  label_threshold: null   # pixel threshold of the fg/bg MSE split in the logs (0.1)
  proprio_weight: 0.0     # + this x MSE of the predicted proprio in z-scored units (0: DINO-WM's loss)
  warm_start: ${warm_start}   # train.yaml's: a dense checkpoint to fine-tune from
  rollout_steps: ${rollout.steps}   # train.yaml's rollout: 1 = teacher forcing (DINO-WM)
  rollout_detach: ${rollout.detach}
data:
  num_pred: ${rollout.steps}        # windows of num_hist + rollout.steps frames

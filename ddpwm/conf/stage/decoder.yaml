# @package _global_
# Pixel decoder on detached frozen encoder features (DINO-WM): MSE to the frames (+ latent_weight x latent loss).
stage:
  name: decoder
  monitor: val/loss
module:
  _target_: ddpwm.training.DecoderModule
  model: ${model.decoder}
  lr: ${lr.decoder}          # null: optimizer.lr (DINO-WM: 3e-4, train.yaml)
  latent_weight: 0.0
data:
  num_pred: 1
  return_visual: true

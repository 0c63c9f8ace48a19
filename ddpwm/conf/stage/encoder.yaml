# @package _global_
# Self-supervised pretraining of the observation model (issue 8): a ViT patch encoder trained on the dataset's
# frames and actions only (no simulator state), for planning where DINOv2's weights are absent.
#   python train.py stage=encoder env=wall data.data_dir=DATASET
# writes ${paths.output_dir}/encoder.pt after every epoch; use it as encoder=pretrained encoder.ckpt=THAT_FILE.
# Objective (ddpwm/training/encoder_module.py, measured comparison in its docstring): temporal-distance InfoNCE
# on the token-MSE cost (tc) + linear inverse dynamics (idm) + the sparse-change term. PointMaze (fast ball) has
# its own settings in conf/stage_env/encoder_pointmaze.yaml (frameskip 1, sparse term warmed up). Then measure:
#   python -m ddpwm.analysis.landscape env=wall encoder=pretrained ckpt=THAT_FILE
defaults:
  - override /encoder: pretrained   # image_size / patch_size of the ViT trained here
stage:
  name: encoder
  monitor: val/loss
module:
  _target_: ddpwm.training.encoder_module.EncoderPretrainModule
  vit: {embed_dim: 96, depth: 3, num_heads: 4, mlp_ratio: 4.0, seed: 0}
  tc_weight: 1.0
  idm_weight: 1.0
  idm_scale: 0.25
  sparse_weight: 1.0
  sparse_start_step: 0     # sparse warm-up: weight 0 before this optimizer step,
  sparse_ramp_steps: 0     # then a linear ramp to sparse_weight over this many steps (0 / 0: from the start)
  sparse_max_offset: 1     # sparse term over frame pairs 1..this many frames apart (1: consecutive frames)
  init_tau: 0.1
  change_threshold: 0.02
  warmup_steps: 50
  export_path: null        # null: ${paths.output_dir}/encoder.pt
  model: null              # no world model in this stage
  init_from: null
data:
  num_hist: 1
  num_pred: 5              # windows of 6 frames, frameskip env steps apart: offsets 1..5 model steps
  batch_size: 16
  use_cache: false
  return_visual: true
optimizer:
  lr: 2.0e-3
  weight_decay: 0.05
trainer:
  max_epochs: 100
  max_steps: 800
  limit_val_batches: 20

# Root config of pretrain.py: self-supervised pretraining of the project's ViT patch encoder (encoder=ssl) on a
# task's frames and actions only (no simulator state, no world model), for planning where DINOv2's weights are
# absent. The objective and why: ddpwm/training/encoder_module.py; measurements: docs/encoder.md.
#   python pretrain.py env=wall data.data_dir=DATASET   -> outputs/wall/encoder/encoder.pt
#   python pretrain.py experiment=wall_cpu              -> outputs/wall_cpu/encoder/encoder.pt (train.py's encoder.ckpt)
#   python pretrain.py debug=smoke
# then: python train.py encoder=ssl ckpt=THAT_FILE ...;  python -m ddpwm.analysis.landscape env=wall ckpt=THAT_FILE
defaults:
  - common
  - env: pusht
  - data: default
  - encoder: ssl        # image_size / patch_size of the ViT trained here
  - trainer: default
  - logger: tensorboard
  - callbacks: default
  - experiment: null    # the same experiments as train.py: their task, data and encoder size apply here
  # pretraining's own settings (below) come after the experiment: an experiment's batch size, feature cache and
  # epochs are the world-model stages' (an experiment or debug=smoke may also size the world models under
  # `model`: unused here)
  - _self_
  - debug: null

stage:
  name: encoder         # outputs/<experiment_name>/encoder
  monitor: val/loss

module:
  _target_: ddpwm.training.encoder_module.EncoderPretrainModule
  vit: {embed_dim: 96, depth: 3, num_heads: 4, mlp_ratio: 4.0, seed: 0}
  tc_weight: 1.0
  idm_weight: 1.0
  idm_scale: 0.25
  # The sparse term: a task may set its own in its env config's `pretrain:` node (PointMaze:
  # ddpwm/conf/env/pointmaze.yaml); the fallback after the comma is every other task's. Warm-up: weight 0 before
  # optimizer step sparse_start_step, then a linear ramp to sparse_weight over sparse_ramp_steps (0 / 0: from the
  # start); the term covers frame pairs 1..sparse_max_offset frames apart (1: consecutive frames).
  sparse_weight: ${oc.select:env.pretrain.sparse_weight,1.0}
  sparse_start_step: ${oc.select:env.pretrain.sparse_start_step,0}
  sparse_ramp_steps: ${oc.select:env.pretrain.sparse_ramp_steps,0}
  sparse_max_offset: ${oc.select:env.pretrain.sparse_max_offset,1}
  # action-conditioned latent prediction against an EMA target (JEPA), VICReg variance / covariance against
  # collapse, linear per-patch pixel reconstruction (ddpwm/training/encoder_objectives.py); 0 switches a term off
  jepa_weight: 0.0
  jepa_horizon: 3
  ema_momentum: 0.996
  predictor: {depth: 2, num_heads: 4, mlp_ratio: 2.0}
  vc_weight: 0.0
  cov_weight: 0.0
  vc_target_std: 1.0
  recon_weight: 0.0
  recon_blur_sigma: 0.0    # > 0: the reconstruction target adds each patch's mean colour in a blurred frame
  recon_blur_weight: 1.0
  init_tau: 0.1
  change_threshold: 0.02
  warmup_steps: 50
  export_path: null     # null: ${paths.output_dir}/encoder.pt

data:
  num_hist: 1
  num_pred: 5           # windows of 6 frames, frameskip env steps apart: offsets 1..5 model steps
  frameskip: ${oc.select:env.pretrain.frameskip,${env.frameskip}}   # the task's, unless its env.pretrain says
  batch_size: 16
  use_cache: false      # the encoder being trained has no features to cache
  return_visual: true

optimizer:
  lr: 2.0e-3
  weight_decay: 0.05

trainer:
  max_epochs: -1        # the budget is max_steps, whatever the dataset's size (-1: no epoch limit)
  max_steps: 800
  limit_val_batches: 20
# bounded by its steps alone: no validation early stopping (experiment=<task>_cpu adds it for the world-model stages)
callbacks:
  early_stopping: null

experiment_name: pusht112h3_s0_dense
tags:
- pusht
- cpu
seed: 0
torch_threads: 1
train: true
ckpt_path: last
optimizer:
  _target_: torch.optim.AdamW
  _partial_: true
  lr: 0.0007
  weight_decay: 0.01
scheduler: null
module:
  _recursive_: false
  encoder:
    kind: ssl
    ckpt: /work/runs/pusht_recon320_s0/encoder/encoder.pt
    image_size: 112
    patch_size: 8
    dtype: float32
  settings:
    env_id: ddpwm/PushT-v0
    frameskip: 5
    num_hist: 3
    action_dim: 2
    proprio_dim: 4
  optimizer:
    _target_: torch.optim.AdamW
    _partial_: true
    lr: 0.0007
    weight_decay: 0.01
  scheduler: null
  model:
    kind: dense
    proprio_emb_dim: 10
    action_emb_dim: 10
    depth: 3
    heads: 4
    head_dim: 32
    mlp_dim: 512
    dropout: 0.1
  lr: null
  init_from: null
  experiment_dir: /work/runs/pusht112h3_s0_dense
  _target_: ddpwm.training.DenseModule
  label_threshold: null
  proprio_weight: 10
  warm_start: zoo/pusht/dense-proprio10-112px/model.ckpt
  rollout_steps: 1
  rollout_detach: false
smoke_data: null
paths:
  output_root: /work/runs
  experiment_dir: /work/runs/pusht112h3_s0_dense
  output_dir: /work/runs/pusht112h3_s0_dense/dense
init_from: null
warm_start: zoo/pusht/dense-proprio10-112px/model.ckpt
ckpt: null
rollout:
  steps: 1
  detach: false
lr:
  ddpwm: null
  dense: null
  decoder: null
env:
  name: pusht
  id: ddpwm/PushT-v0
  kwargs:
    image_size: 112
  action_dim: 2
  proprio_dim: 4
  state_dim: 7
  frameskip: 5
  num_hist: 3
  episode_length: 200
  eval_episodes: 50
  goal_horizon: 5
  planner:
    iterations: 30
    alpha: 1.0
    step_budget: 50
data:
  _target_: ddpwm.datamodules.TrajectoryDataModule
  data_dir: /work/data/pusht112_1k
  num_hist: 3
  num_pred: 1
  frameskip: 5
  batch_size: 32
  val_fraction: 0.1
  split_seed: 42
  num_workers: 0
  encoder:
    kind: ssl
    ckpt: /work/runs/pusht_recon320_s0/encoder/encoder.pt
    image_size: 112
    patch_size: 8
    dtype: float32
  use_cache: true
  return_visual: null
  image_size: 112
  image_cache: true
  cache_batch_size: 64
  cache_autocast: null
  token_dtype: float16
  strict: true
  window_stride: 4
  seed: 0
  pin_memory: false
  drop_last: true
  progress: true
encoder:
  kind: ssl
  ckpt: /work/runs/pusht_recon320_s0/encoder/encoder.pt
  image_size: 112
  patch_size: 8
  dtype: float32
model:
  ddpwm:
    kind: ddpwm
    use_lrm: true
    proprio_emb_dim: 10
    action_emb_dim: 10
    fusion:
      heads: 4
      head_dim: null
      dropout: 0.1
      include_current: false
      norm: pre
      temporal_index: end
    localizer:
      proj_dim: 64
      depth: 3
      heads: 2
      head_dim: 32
      mlp_ratio: 4.0
      dropout: 0.1
      tau: 0.5
      prior: 0.01
      head_hidden: null
      head_act: gelu
    primary:
      depth: 3
      heads: 4
      head_dim: 32
      mlp_dim: 512
      dropout: 0.1
      k_min: 8
      pad_as_foreground: false
    lrm:
      heads: 4
      head_dim: null
      dropout: 0.0
      residual: current
      norm: pre
      key_pos: false
  dense:
    kind: dense
    proprio_emb_dim: 10
    action_emb_dim: 10
    depth: 3
    heads: 4
    head_dim: 32
    mlp_dim: 512
    dropout: 0.1
  decoder:
    kind: decoder
    channel: 96
    res_blocks: 2
    res_channel: 48
    stages: 2
stage:
  name: dense
  monitor: val/loss
trainer:
  _target_: lightning.pytorch.Trainer
  default_root_dir: /work/runs/pusht112h3_s0_dense/dense
  min_epochs: 1
  max_epochs: 6
  accelerator: auto
  devices: 1
  precision: 32-true
  check_val_every_n_epoch: 1
  log_every_n_steps: 10
  gradient_clip_val: null
  deterministic: false
  plugins:
  - _target_: ddpwm.training.checkpointing.AtomicCheckpointIO
  limit_train_batches: 112
  limit_val_batches: 30
logger:
  csv:
    _target_: ddpwm.utils.loggers.ResumableCSVLogger
    save_dir: /work/runs/pusht112h3_s0_dense/dense
    name: csv
    version: ''
callbacks:
  model_checkpoint:
    _target_: ddpwm.training.checkpointing.StageCheckpoint
    dirpath: /work/runs/pusht112h3_s0_dense/dense/checkpoints
    filename: epoch{epoch:03d}-step{step:06d}
    monitor: val/loss
    mode: min
    save_top_k: 3
    save_last: true
    auto_insert_metric_name: false
    every_n_epochs: 1
  lr_monitor:
    _target_: lightning.pytorch.callbacks.LearningRateMonitor
    logging_interval: epoch
  progress_bar:
    _target_: lightning.pytorch.callbacks.TQDMProgressBar
    refresh_rate: 20
  early_stopping:
    _target_: ddpwm.training.checkpointing.EarlyStoppingToBest
    monitor: val/loss
    mode: min
    patience: 5
    min_delta: 0.0

experiment_name: granular112px_s0
tags:
- granular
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
    kind: pixels
    ckpt: null
    image_size: 112
    patch_size: 8
    normalize: dino_wm
    dtype: float32
  settings:
    env_id: ddpwm/Granular-v0
    frameskip: 1
    num_hist: 1
    action_dim: 4
    proprio_dim: 2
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
  experiment_dir: /work/runs/granular112px_s0
  _target_: ddpwm.training.DenseModule
  label_threshold: null
  proprio_weight: 0.0
  warm_start: null
smoke_data: null
paths:
  output_root: /work/runs
  experiment_dir: /work/runs/granular112px_s0
  output_dir: /work/runs/granular112px_s0/dense
init_from: null
warm_start: null
ckpt: null
rollout:
  steps: 1
  detach: false
lr:
  ddpwm: null
  dense: null
  decoder: null
env:
  name: granular
  id: ddpwm/Granular-v0
  kwargs:
    image_size: 112
  action_dim: 4
  proprio_dim: 2
  state_dim: 2048
  frameskip: 1
  num_hist: 1
  episode_length: 5
  eval_episodes: 10
  goal_horizon: null
  planner:
    iterations: 30
    alpha: 0.0
    step_budget: 5
data:
  _target_: ddpwm.datamodules.TrajectoryDataModule
  data_dir: /work/data/granular112_1k
  num_hist: 1
  num_pred: 1
  frameskip: 1
  batch_size: 32
  val_fraction: 0.1
  split_seed: 42
  num_workers: 0
  encoder:
    kind: pixels
    ckpt: null
    image_size: 112
    patch_size: 8
    normalize: dino_wm
    dtype: float32
  use_cache: true
  return_visual: null
  image_size: 112
  image_cache: true
  cache_batch_size: 64
  cache_autocast: null
  token_dtype: float16
  strict: true
  window_stride: 1
  seed: 0
  pin_memory: false
  drop_last: true
  progress: true
encoder:
  kind: pixels
  ckpt: null
  image_size: 112
  patch_size: 8
  normalize: dino_wm
  dtype: float32
model:
  ddpwm:
    kind: ddpwm
    use_lrm: true
    proprio_emb_dim: 10
    action_emb_dim: 10
    fusion:
      heads: 4
      dropout: 0.1
      include_current: false
    localizer:
      proj_dim: 64
      depth: 3
      heads: 2
      head_dim: 32
      mlp_ratio: 4.0
      dropout: 0.1
      tau: 0.5
      prior: 0.01
    primary:
      depth: 3
      heads: 4
      head_dim: 32
      mlp_dim: 512
      dropout: 0.1
      k_min: 8
    lrm:
      heads: 4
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
  default_root_dir: /work/runs/granular112px_s0/dense
  min_epochs: 1
  max_epochs: 15
  accelerator: auto
  devices: 1
  precision: 32-true
  check_val_every_n_epoch: 1
  log_every_n_steps: 10
  gradient_clip_val: null
  deterministic: false
  plugins:
  - _target_: ddpwm.training.checkpointing.AtomicCheckpointIO
logger:
  csv:
    _target_: ddpwm.utils.loggers.ResumableCSVLogger
    save_dir: /work/runs/granular112px_s0/dense
    name: csv
    version: ''
callbacks:
  model_checkpoint:
    _target_: ddpwm.training.checkpointing.StageCheckpoint
    dirpath: /work/runs/granular112px_s0/dense/checkpoints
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

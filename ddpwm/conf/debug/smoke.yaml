# @package _global_
# Shrinks any run to seconds (what the tests use): Wall task, a tiny random-init DINOv2 at 56 px (4 x 4 patches),
# tiny models of every kind (`model` below), a self-made dataset of a few short episodes, a few steps.
#   python train.py stage=all debug=smoke
#   python pretrain.py debug=smoke        (the encoder at pretrain.yaml's size, on the same tiny dataset)
defaults:
  - override /env: wall
  - override /logger: csv
experiment_name: smoke
torch_threads: 1        # tiny ops: one thread beats several on a busy machine
encoder:
  pretrained: false
  image_size: 56
  arch: {hidden_size: 32, num_hidden_layers: 1, num_attention_heads: 2, intermediate_size: 64}
data:
  num_hist: 2           # two frames of history, so the smoke run exercises HistoryFusion
  data_dir: null        # made by ddpwm.training.smoke_data from smoke_data below
  batch_size: 8
  num_workers: 0
  progress: false
  val_fraction: 0.25
smoke_data:
  env: wall
  env_kwargs: {image_size: 56}
  episodes: 8
  episode_length: 30
  seed: 0
  root: ${paths.output_root}/smoke_data
optimizer:
  lr: 1.0e-2            # a tiny model and a dozen steps: a larger step so a smoke run visibly learns
trainer:
  max_epochs: 3
  limit_train_batches: 4
  limit_val_batches: 2
  log_every_n_steps: 1
  enable_model_summary: false
callbacks:
  progress_bar:
    refresh_rate: 0
model:                  # tiny models, one per kind
  ddpwm:
    fusion: {heads: 2, dropout: 0.0}
    # prior 0.5 (zero head bias): a dozen steps cannot lift the head from the sparse default prior (0.01), and
    # stages primary and lrm only train where the localizer flags patches
    localizer: {proj_dim: 16, depth: 1, heads: 2, head_dim: 8, dropout: 0.0, prior: 0.5}
    primary: {depth: 1, heads: 2, head_dim: 8, mlp_dim: 32, dropout: 0.0, k_min: 4}
    lrm: {heads: 2}
  dense: {depth: 1, heads: 2, head_dim: 8, mlp_dim: 32, dropout: 0.0}
  decoder: {channel: 16, res_blocks: 1, res_channel: 8, stages: 1}

# @package _global_
# The CPU scale: what every <task>_cpu experiment shares (each lists `- cpu` first), and on its own the CPU scale
# on any task:  python pretrain.py experiment=cpu env=rope data.data_dir=DIR  (then train.py, the same overrides).
# Chosen so that the encoder, DDP-WM, the dense baseline and the decoder train, and CEM plans, on a 2-core CPU
# machine without DINOv2's weights:
#   - encoder: the project's self-supervised ViT (encoder=ssl: 96-dim, 3 layers, 8-px patches) at 64 px, 8 x 8 = 64
#     patches, pretrained by `pretrain.py experiment=<task>_cpu` on the task's own frames and actions into
#     <experiment_dir>/encoder/encoder.pt. It is NOT DINOv2 (whose weights cannot be downloaded here); results name
#     it ("ssl-vit-64px-p8-d96x3"). With DINOv2's weights, add encoder=dinov2 encoder.weights=...
#     encoder.image_size=224 env.kwargs.image_size=224;
#   - models: the paper's architecture shrunk (`model` below);
#   - the feature cache (the frozen encoder runs once per frame), batch 32, one torch thread;
#   - training to convergence: validation early stopping (callbacks=early_stopping: patience 5 epochs on
#     stage.monitor, then the best checkpoint's weights; finished.json records the stopping epoch) under the
#     trainer's 100-epoch cap (the paper's). Each stage of a chain starts from the previous stage's best
#     checkpoint. pretrain.py keeps its step budget and no early stopping.
# Optimizer (AdamW 7e-4, wd 0.01, constant lr), history and frameskip stay the task's (paper) settings.
# DINO-WM's learning rates for the dense baseline and the decoder are an option (train.yaml's lr, not yet measured
# here): python train.py experiment=<task>_cpu stage=dense lr.dense=5e-4; stage=decoder lr.decoder=3e-4.
defaults:
  - override /encoder: ssl
  - override /callbacks: early_stopping
experiment_name: ${env.name}_cpu
tags: [cpu]
# One torch thread: on a shared 2-core machine two threads spin-wait for each other and a step takes many times
# longer (docs/reproduction.md). On an idle machine torch_threads=null may be faster.
torch_threads: 1
env:
  kwargs: {image_size: 64}
encoder:
  ckpt: ${paths.experiment_dir}/encoder/encoder.pt
  image_size: 64
data:
  batch_size: 32
  use_cache: true
  num_workers: 0
model:
  # DDP-WM for a 2-core CPU and 64 patches
  ddpwm:
    fusion: {heads: 4}
    localizer: {proj_dim: 64, depth: 3, heads: 2, head_dim: 32}
    primary: {depth: 3, heads: 4, head_dim: 32, mlp_dim: 512, k_min: 8}   # k_min 8 of 64 patches (paper: 32 of 196)
    lrm: {heads: 4}
  # the dense baseline, shrunk as DDP-WM's primary predictor is
  dense: {depth: 3, heads: 4, head_dim: 32, mlp_dim: 512}
  # the pixel decoder: 8 x 8 tokens -> 128 px (two x4 blocks; the 64-px frames are upsampled to it for the loss),
  # narrower than DINO-WM's (channel 384, 4 res blocks of 128)
  decoder: {channel: 96, res_blocks: 2, res_channel: 48}

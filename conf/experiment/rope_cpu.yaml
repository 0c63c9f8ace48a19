# @package _global_
# Rope at CPU scale: the whole chain (stage=all) on a 2-core CPU machine in under 30 minutes of training.
# What differs from experiment=rope (paper scale), all for speed, nothing else:
#   - 112 px images: 8 x 8 = 64 patches instead of 196;
#   - DINOv2 with seeded random weights (encoder=random, "dinov2-random-init"): this machine has no DINOv2
#     weights; where you have them, add encoder=dinov2 encoder.weights=... to the command;
#   - bf16 autocast in the encoder and the feature cache (features computed once per frame, not per epoch);
#   - a small dataset: 200 episodes of 5 steps, a window every 1 env step(s) (data.window_stride)
#       python -m ddpwm.data.collect env=rope episodes=200 episode_length=5 env.kwargs.img_size=112 output_dir=data/rope_cpu
#   - batch 32, 3 epochs per stage.
# The model dims, optimizer (AdamW lr 7e-4, wd 0.01, constant lr), history and frameskip are the paper's.
# Sizing: on this machine one training step of batch 32 at 64 patches costs, single-threaded, 0.75 / 1.85 / 0.66
# CPU-s (localizer / primary / lrm, history 1; history 3 about 3x), measured with the stage modules on synthetic
# batches; the chain was not run end to end here (the machine was shared, load 12-16).
defaults:
  - override /env: rope
  - override /encoder: random
# One torch thread: on a shared 2-core machine two threads spin-wait for each other and a step takes ~50x
# longer (measured: ~65 s per localizer step at 2 threads under load 11-19; 1 thread ran the localizer stage's
# 3 epochs in 3.5 min). On an idle machine torch_threads=null may be faster.
torch_threads: 1
experiment_name: rope_cpu
tags: [rope, cpu]
encoder:
  image_size: 112
  dtype: bfloat16
data:
  data_dir: data/rope_cpu
  batch_size: 32
  use_cache: true
  num_workers: 0
  window_stride: 1
trainer:
  max_epochs: 3
  accelerator: cpu

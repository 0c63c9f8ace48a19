# @package _global_
# Push-T at CPU scale: the whole chain (stage=all) on a 2-core CPU machine in well under 30 minutes.
# What differs from experiment=pusht (paper scale), all for speed, nothing else:
#   - 112 px images: 8 x 8 = 64 patches instead of 196;
#   - DINOv2 with seeded random weights (encoder=random, "dinov2-random-init"): this machine has no DINOv2
#     weights; where you have them, add encoder=dinov2 encoder.weights=... to the command;
#   - bf16 autocast in the encoder and the feature cache (features computed once per frame);
#   - a small dataset: 60 episodes of 100 steps
#       python -m ddpwm.data.collect env=pusht episodes=60 episode_length=100 env.kwargs.img_size=112 output_dir=data/pusht_cpu
#   - batch 32, 2 epochs per stage.
# The model dims, optimizer (AdamW lr 7e-4, wd 0.01, constant lr), history and frameskip are the paper's.
defaults:
  - override /env: pusht
  - override /encoder: random
experiment_name: pusht_cpu
tags: [pusht, cpu]
encoder:
  image_size: 112
  dtype: bfloat16
data:
  data_dir: data/pusht_cpu
  batch_size: 32
  use_cache: true
  num_workers: 0
trainer:
  max_epochs: 2
  accelerator: cpu

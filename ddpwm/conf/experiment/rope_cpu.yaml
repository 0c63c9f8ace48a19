# @package _global_
# Rope at CPU scale; the settings every CPU-scale experiment shares are in conf/experiment/cpu.yaml.
#   python -m ddpwm.data.collect env=rope episodes=200 episode_length=5 env.kwargs.image_size=64 output_dir=data/rope_cpu
#   python pretrain.py experiment=rope_cpu            # our encoder -> outputs/rope_cpu/encoder/encoder.pt
#   python train.py experiment=rope_cpu stage=all     # DDP-WM: localizer -> primary -> lrm
#   python train.py experiment=rope_cpu stage=dense   # the DINO-WM baseline, same data and encoder
# Data: 200 episodes of 5 steps (1,000 transitions), a window every env step; each stage until validation
# early stopping (cpu.yaml; the measured run had 30 epochs per stage: 3 left the localizer
# untrained). Results: docs/reproduction.md (Rope).
defaults:
  - cpu
  - override /env: rope
experiment_name: rope_cpu
tags: [rope, cpu]
data:
  data_dir: data/rope_cpu
  window_stride: 1

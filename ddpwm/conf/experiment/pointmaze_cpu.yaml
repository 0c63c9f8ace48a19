# @package _global_
# PointMaze at CPU scale; the settings every CPU-scale experiment shares are in conf/experiment/cpu.yaml.
#   python -m ddpwm.data.collect env=pointmaze episodes=300 episode_length=100 env.kwargs.image_size=64 output_dir=data/pointmaze_cpu
#   python pretrain.py experiment=pointmaze_cpu            # our encoder -> outputs/pointmaze_cpu/encoder/encoder.pt
#   python train.py experiment=pointmaze_cpu stage=all     # DDP-WM: localizer -> primary -> lrm
#   python train.py experiment=pointmaze_cpu stage=dense   # the DINO-WM baseline, same data and encoder
# Data: 300 episodes of 100 steps, a window every 4 env steps; each stage until
# validation early stopping (cpu.yaml; the measured run had 3 epochs per stage). The encoder's PointMaze
# settings are in conf/env/pointmaze.yaml (`pretrain:`). Results: docs/reproduction.md (PointMaze).
defaults:
  - cpu
  - override /env: pointmaze
experiment_name: pointmaze_cpu
tags: [pointmaze, cpu]
data:
  data_dir: data/pointmaze_cpu
  window_stride: 4

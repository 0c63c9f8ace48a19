# @package _global_
# Granular at CPU scale; the settings every CPU-scale experiment shares are in conf/experiment/cpu.yaml.
#   python -m ddpwm.data.collect env=granular episodes=200 episode_length=5 env.kwargs.image_size=64 output_dir=data/granular_cpu
#   python pretrain.py experiment=granular_cpu            # our encoder -> outputs/granular_cpu/encoder/encoder.pt
#   python train.py experiment=granular_cpu stage=all     # DDP-WM: localizer -> primary -> lrm
#   python train.py experiment=granular_cpu stage=dense   # the DINO-WM baseline, same data and encoder
# Data: 200 episodes of 5 steps, a window every env step; each stage until validation
# early stopping (cpu.yaml; the measured run had 30 epochs per stage, as rope_cpu).
# Results: docs/reproduction.md (Granular).
defaults:
  - cpu
  - override /env: granular
experiment_name: granular_cpu
tags: [granular, cpu]
data:
  data_dir: data/granular_cpu
  window_stride: 1

# @package _global_
# Wall at CPU scale; the settings every CPU-scale experiment shares are in conf/experiment/cpu.yaml.
#   python -m ddpwm.data.collect env=wall episodes=300 episode_length=50 env.kwargs.image_size=64 output_dir=data/wall_cpu
#   python pretrain.py experiment=wall_cpu            # our encoder -> outputs/wall_cpu/encoder/encoder.pt
#   python train.py experiment=wall_cpu stage=all     # DDP-WM: localizer -> primary -> lrm
#   python train.py experiment=wall_cpu stage=dense   # the DINO-WM baseline, same data and encoder
#   python train.py experiment=wall_cpu stage=decoder # for the open-loop pixel error
# Data: 300 episodes x 50 steps (the paper: 1,920), a window every 2 env steps; each stage until
# validation early stopping (cpu.yaml; the measured run of docs/reproduction.md had 8 epochs per stage).
# Results and timings: docs/reproduction.md (Wall).
defaults:
  - cpu
  - override /env: wall
experiment_name: wall_cpu
tags: [wall, cpu]
data:
  data_dir: data/wall_cpu
  window_stride: 2

# @package _global_
# Push-T at CPU scale; the settings every CPU-scale experiment shares are in conf/experiment/cpu.yaml.
#   python -m ddpwm.data.collect env=pusht episodes=300 episode_length=100 env.kwargs.image_size=64 output_dir=data/pusht_cpu
#   python pretrain.py experiment=pusht_cpu            # our encoder -> outputs/pusht_cpu/encoder/encoder.pt
#   python train.py experiment=pusht_cpu stage=all     # DDP-WM: localizer -> primary -> lrm
#   python train.py experiment=pusht_cpu stage=dense   # the DINO-WM baseline, same data and encoder
# Data: 300 episodes of 100 steps, a window every 4 env steps; each stage until validation
# early stopping (cpu.yaml; the measured runs had 3 and 8 epochs per stage, 8 the better one).
# Planned with held-out goal data (plan.py dataset=...): results in docs/reproduction.md (Push-T).
defaults:
  - cpu
  - override /env: pusht
experiment_name: pusht_cpu
tags: [pusht, cpu]
data:
  data_dir: data/pusht_cpu
  window_stride: 4

# @package _global_
# Granular at the paper's scale: DINOv2 ViT-S/14 at 196 px (N = 196 patches, 404-d tokens), history 1, frameskip 1 (conf/env),
# the Appendix D model dims (conf/model), AdamW lr 7e-4, weight decay 0.01, batch 64, constant lr, 100 epochs.
#   python -m ddpwm.data.collect env=granular output_dir=data/granular     (or ingest DINO-WM's dataset)
#   python train.py experiment=granular stage=all          (stage=dense for the DINO-WM baseline)
defaults:
  - override /env: granular
experiment_name: granular
tags: [granular, paper]
data:
  data_dir: data/granular
  batch_size: 64
  use_cache: true         # the frozen encoder runs once per frame (feature cache), not once per epoch
trainer:
  max_epochs: 100

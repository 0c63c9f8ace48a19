# DINOv2 ViT-S/14 architecture with seeded random weights: the stand-in where the pretrained weights are not
# available, named "dinov2-random-init" in every log and result.
defaults:
  - dinov2
  - _self_
pretrained: false

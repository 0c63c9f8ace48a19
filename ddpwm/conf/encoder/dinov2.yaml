# Frozen DINOv2 ViT-S/14 observation model (ddpwm.models.encoders): patch tokens (B, 196, 384) at 196 px.
# weights: a hub id (read from the local HF cache: this machine is offline), a local HF save_pretrained folder,
# or the official dinov2_vits14_pretrain.pth. Without weights use encoder=random (seeded random init).
kind: dinov2
weights: facebook/dinov2-small
pretrained: true
image_size: 196
normalize: dino_wm
dtype: float32          # bfloat16: CPU autocast, about 3x faster (part of the feature-cache key)
seed: 0
allow_download: false
arch: {}

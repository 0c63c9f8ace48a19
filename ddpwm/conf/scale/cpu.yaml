# @package _global_
# What every CPU-scale experiment (experiment=<task>_cpu) shares, chosen so that the encoder, DDP-WM, the dense
# baseline and the decoder train, and CEM plans, on a 2-core CPU machine without DINOv2's weights:
#   - encoder: the project's self-supervised ViT (encoder=pretrained: 96-dim, 3 layers, 8-px patches) at 64 px,
#     8 x 8 = 64 patches, pretrained by `train.py experiment=<task>_cpu stage=encoder` on the task's own frames
#     and actions into <experiment_dir>/encoder/encoder.pt (conf/stage/encoder.yaml). It is NOT DINOv2 (whose
#     weights cannot be downloaded here); results name it ("ssl-vit-64px-p8-d96x3"). With DINOv2's weights, add
#     encoder=dinov2 encoder.weights=... encoder.image_size=224 env.kwargs.image_size=224;
#   - models: the paper's architecture shrunk (conf/model_scale/cpu_{ddpwm,dense}.yaml);
#   - the feature cache (the frozen encoder runs once per frame), batch 32, one torch thread.
# Optimizer (AdamW 7e-4, wd 0.01, constant lr), history and frameskip stay the task's (paper) settings.
defaults:
  - override /encoder: pretrained
# One torch thread: on a shared 2-core machine two threads spin-wait for each other and a step takes ~50x
# longer (measured: ~65 s per localizer step at 2 threads under load 11-19). On an idle machine
# torch_threads=null may be faster.
torch_threads: 1
env:
  kwargs: {image_size: 64}
encoder:
  ckpt: ${paths.experiment_dir}/encoder/encoder.pt
  image_size: 64
data:
  batch_size: 32
  use_cache: true
  num_workers: 0

# Raw pixel patches as the observation model (ddpwm.models.encoders.pixels): no weights, tokens (B, N, 3*p*p) in
# [-1, 1]. Under an experiment that sets encoder.ckpt (the CPU scale), add encoder.ckpt=null.
kind: pixels
ckpt: null
image_size: 64
patch_size: 8
normalize: dino_wm
dtype: float32

# Raw pixel patches as the observation model (ddpwm.models.encoders.pixels): no weights, tokens (B, N, 3*p*p) in
# [-1, 1]. Under an experiment that sets encoder.ckpt (the CPU scale), add encoder.ckpt=null.
kind: pixels
ckpt: null
image_size: 64
patch_size: 8
normalize: dino_wm
dtype: float32
# > 0: each token also carries its patch's mean colour in the frame blurred by a Gaussian of this std (pixels
# of image_size), its squared error counting blur_weight^2 times a raw pixel's (ddpwm.models.encoders.pixels)
blur_sigma: 0
blur_weight: 1

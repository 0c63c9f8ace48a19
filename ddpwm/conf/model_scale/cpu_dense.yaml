# The DINO-WM dense baseline at CPU scale (scale=cpu, every *_cpu experiment), shrunk as DDP-WM's primary predictor is.
depth: 3
heads: 4
head_dim: 32
mlp_dim: 512

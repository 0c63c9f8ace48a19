# DDP-WM at CPU scale (scale=cpu, every *_cpu experiment): the paper's parts, shrunk for a 2-core CPU and 64 patches.
fusion: {heads: 4}
localizer: {proj_dim: 64, depth: 3, heads: 2, head_dim: 32}
primary: {depth: 3, heads: 4, head_dim: 32, mlp_dim: 512, k_min: 8}   # k_min 8 of 64 patches (paper: 32 of 196)
lrm: {heads: 4}

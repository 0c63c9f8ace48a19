# Tiny dense baseline for debug=smoke.
depth: 1
heads: 2
head_dim: 8
mlp_dim: 32
dropout: 0.0

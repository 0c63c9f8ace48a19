# DINO-WM dense baseline: ViT over num_hist x N tokens of 404, frame-causal mask, teacher forcing.
kind: dense
proprio_emb_dim: 10
action_emb_dim: 10
depth: 6
heads: 16
head_dim: 64
mlp_dim: 2048
dropout: 0.1

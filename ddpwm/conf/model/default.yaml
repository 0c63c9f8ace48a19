# The three model kinds at the paper's sizes; a stage trains one of them (its module.model: ${model.<kind>}).
# Sizes fixed by the encoder and data (num_patches, visual_dim, proprio_dim, action_dim, num_hist) are filled in
# by the stage module. experiment=<task>_cpu (conf/experiment/cpu.yaml) and debug=smoke shrink each kind.
#   python train.py stage=primary model.ddpwm.primary.depth=4

# DDP-WM (paper Appendix D and the reference release): stages localizer, primary, lrm (all).
ddpwm:
  kind: ddpwm
  use_lrm: true
  proprio_emb_dim: 10
  action_emb_dim: 10
  # one cross-attention layer, dim 404 (head_dim null: dim / heads); norm: pre | post, temporal_index: end | start
  # (post / start: the official release's layout); ddpwm/models/history_fusion.py
  fusion: {heads: 4, head_dim: null, dropout: 0.1, include_current: false, norm: pre, temporal_index: end}
  # head_hidden null: proj_dim; head_act: gelu | relu (the official release's head); ddpwm/models/localizer.py
  localizer: {proj_dim: 192, depth: 6, heads: 3, head_dim: 64, mlp_ratio: 4.0, dropout: 0.1, tau: 0.5, prior: 0.01,
              head_hidden: null, head_act: gelu}
  # dim 404; pad_as_foreground: the official release's padding (ddpwm/models/primary.py)
  primary: {depth: 6, heads: 16, head_dim: 64, mlp_dim: 2048, dropout: 0.1, k_min: 32, pad_as_foreground: false}
  # one cross-attention layer, dim 404 (head_dim null: dim / heads); residual: current | fused (Eq. 3's z'_t),
  # norm: pre | post, key_pos: keys = fg + e_pos (the official release); ddpwm/models/lrm.py
  lrm: {heads: 4, head_dim: null, dropout: 0.0, residual: current, norm: pre, key_pos: false}

# DINO-WM dense baseline (stage dense): ViT over num_hist x N tokens of 404, frame-causal mask, teacher forcing.
dense:
  kind: dense
  proprio_emb_dim: 10
  action_emb_dim: 10
  depth: 6
  heads: 16
  head_dim: 64
  mlp_dim: 2048
  dropout: 0.1

# DINO-WM-style pixel decoder (stage decoder; VQ-VAE decoder, quantisation off): 14x14 tokens -> 224 px (two x4
# upsampling blocks).
decoder:
  kind: decoder
  channel: 384
  res_blocks: 4
  res_channel: 128
  stages: 2

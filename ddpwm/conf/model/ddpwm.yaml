# DDP-WM (paper Appendix D and the reference release). Sizes fixed by the encoder and data (num_patches,
# visual_dim, proprio_dim, action_dim, num_hist) are filled in by the stage module.
kind: ddpwm
use_lrm: true
proprio_emb_dim: 10
action_emb_dim: 10
fusion: {heads: 4, dropout: 0.1, include_current: false}         # one cross-attention layer, dim 404
localizer: {proj_dim: 192, depth: 6, heads: 3, head_dim: 64, mlp_ratio: 4.0, dropout: 0.1, tau: 0.5, prior: 0.01}
primary: {depth: 6, heads: 16, head_dim: 64, mlp_dim: 2048, dropout: 0.1, k_min: 32}   # dim 404
lrm: {heads: 4, dropout: 0.0}                                      # one cross-attention layer, dim 404

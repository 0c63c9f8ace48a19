# Tiny DDP-WM for debug=smoke (chosen as debug_model=<debug>_<model> by train.yaml).
fusion: {heads: 2, dropout: 0.0}
# prior 0.5 (zero head bias): a dozen steps cannot lift the head from the sparse default prior (0.01), and
# stages 2-3 only train where the localizer flags patches
localizer: {proj_dim: 16, depth: 1, heads: 2, head_dim: 8, dropout: 0.0, prior: 0.5}
primary: {depth: 1, heads: 2, head_dim: 8, mlp_dim: 32, dropout: 0.0, k_min: 4}
lrm: {heads: 2}

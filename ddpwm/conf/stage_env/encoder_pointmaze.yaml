# @package _global_
# PointMaze settings of the encoder stage (python train.py stage=encoder env=pointmaze), picked by conf/train.yaml's
# `optional stage_env@_global_: ${stage}_${env}`; other stages and tasks keep conf/stage/encoder.yaml as it is.
# The ball moves fast: windows one env step apart give the contrastive term learnable positives, and the sparse
# term, applied from the start, keeps the agent's coordinate from forming (Spearman 0.59-0.63). So it starts at
# step 400, once tc has put the coordinate into the tokens, ramps to weight 2 by step 600, and covers frame pairs
# up to 5 apart: one model step of the landscape (env frameskip 5), where one-frame sparsity did not carry over.
# Measured (ddpwm/training/encoder_module.py docstring; python -m ddpwm.analysis.landscape env=pointmaze, 64 px,
# 300 x 100-step episodes, 800 steps, ~5.5 min on 2 shared cores): Spearman / flat / change_share
# 0.888 / 0.41 / 0.907 (seed 0), 0.921 / 0.42 / 0.929 (seed 1), 0.868 / 0.43 / 0.972 (seed 2),
# 0.940 / 0.30 / 0.941 (train.py as is: seed 42, 4.3 min). Without the warm-up: 0.62 / 0.45 / 1.00.
data:
  frameskip: 1
module:
  sparse_weight: 2.0
  sparse_start_step: 400
  sparse_ramp_steps: 200
  sparse_max_offset: 5
trainer:
  max_steps: 800

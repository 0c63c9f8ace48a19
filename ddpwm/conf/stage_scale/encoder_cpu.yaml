# @package _global_
# The encoder stage at CPU scale (python train.py experiment=<task>_cpu stage=encoder), picked by conf/train.yaml's
# `optional stage_scale@_global_: ${stage}_${scale}` after the experiment: the experiments' `trainer.max_epochs`
# (3-8 epochs of the world-model stages) must not bound the encoder, whose budget is conf/stage/encoder.yaml's
# `trainer.max_steps` (800). Without this, Rope's 200 x 5-step episodes (12 encoder batches per epoch) stopped
# after 36 steps, and Push-T's 1600-step run after 960. -1 = no epoch limit (Lightning).
trainer:
  max_epochs: -1

# The default callbacks plus validation early stopping:  python train.py ... callbacks=early_stopping
# Stops a stage when stage.monitor has not improved by min_delta for `patience` validation epochs, then loads the
# best checkpoint's weights into the module (last.ckpt keeps the last state, for resuming). finished.json records
# the stopping epoch, the best checkpoint and its score.
defaults:
  - default
  - _self_
early_stopping:
  _target_: ddpwm.training.checkpointing.EarlyStoppingToBest
  monitor: ${stage.monitor}
  mode: min
  patience: 5
  min_delta: 0.0

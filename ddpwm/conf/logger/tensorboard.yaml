# One TensorBoard run per stage folder (version ""), so ckpt_path=last continues the same run.
tensorboard:
  _target_: lightning.pytorch.loggers.TensorBoardLogger
  save_dir: ${paths.output_dir}
  name: tensorboard
  version: ""
  log_graph: false
  default_hp_metric: false

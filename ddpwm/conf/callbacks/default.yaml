# Top-k and last checkpoints, learning-rate monitor, progress bar.
# StageCheckpoint: Lightning's ModelCheckpoint with last.ckpt written every epoch and on SIGTERM/Ctrl-C.
model_checkpoint:
  _target_: ddpwm.training.checkpointing.StageCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: "epoch{epoch:03d}-step{step:06d}"
  monitor: ${stage.monitor}
  mode: min
  save_top_k: 3
  save_last: true
  auto_insert_metric_name: false
  every_n_epochs: 1
lr_monitor:
  _target_: lightning.pytorch.callbacks.LearningRateMonitor
  logging_interval: epoch
progress_bar:
  _target_: lightning.pytorch.callbacks.TQDMProgressBar
  refresh_rate: 20

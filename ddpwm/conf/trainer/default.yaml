_target_: lightning.pytorch.Trainer
default_root_dir: ${paths.output_dir}
min_epochs: 1
max_epochs: 100       # paper Table: 100 epochs
accelerator: auto
devices: 1
precision: 32-true
check_val_every_n_epoch: 1
log_every_n_steps: 10
gradient_clip_val: null
deterministic: false
# checkpoints written atomically (temp file + fsync + rename): no truncated *.ckpt after a full disk or a kill
plugins:
  - _target_: ddpwm.training.checkpointing.AtomicCheckpointIO

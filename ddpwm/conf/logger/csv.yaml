# metrics.csv in the stage folder; resuming appends to it.
csv:
  _target_: ddpwm.utils.loggers.ResumableCSVLogger   # Lightning CSVLogger that appends on resume
  save_dir: ${paths.output_dir}
  name: csv
  version: ""

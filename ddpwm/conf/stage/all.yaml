# @package _global_
# The DDP-WM chain in one command: each stage is composed with the same overrides and run in turn, each in its
# own folder outputs/<experiment_name>/<stage>, each loading the previous one's best checkpoint.
stage:
  name: all
  chain: [localizer, primary, lrm]
  monitor: val/loss

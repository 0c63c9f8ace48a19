# What train.py (train.yaml) and pretrain.py (pretrain.yaml) share: the run folder of a stage, seed, threads,
# resuming, the optimizer, and the arguments every stage's LightningModule takes. Listed first in both defaults
# lists, so the groups, the experiment and the command line override it.

# outputs/<experiment_name>/<stage>: the stages of one experiment sit side by side, so a stage finds the
# previous stage's best checkpoint (and train.py finds pretrain.py's encoder.pt) without being told.
experiment_name: ${env.name}
tags: [dev]
seed: 42
torch_threads: null     # torch.set_num_threads for this run (null: torch's default)
train: true
# "last" resumes this stage from <output_dir>/checkpoints/last.ckpt, in the same folder and logger run
ckpt_path: null

optimizer:
  _target_: torch.optim.AdamW
  _partial_: true
  lr: 7.0e-4
  weight_decay: 0.01
# constant learning rate (paper Table: "Learning Rate Scheduler: Constant"); a _partial_ LR scheduler may go here
scheduler: null

# The stage's LightningModule: the stage (conf/stage/<stage>.yaml, or pretrain.yaml) sets module._target_ and
# its own arguments; everything a checkpoint must record to rebuild the model comes from here.
module:
  _recursive_: false
  encoder: ${encoder}
  settings:
    env_id: ${env.id}
    frameskip: ${data.frameskip}
    num_hist: ${data.num_hist}
    action_dim: ${env.action_dim}   # one env action; a model step is frameskip x this
    proprio_dim: ${env.proprio_dim}
  optimizer: ${optimizer}
  scheduler: ${scheduler}

# Tiny dataset made when data.data_dir is null (debug=smoke sets it up); null = a dataset is required.
smoke_data: null

paths:
  output_root: ${abspath:outputs}
  experiment_dir: ${paths.output_root}/${experiment_name}
  output_dir: ${paths.experiment_dir}/${stage.name}

hydra:
  run:
    dir: ${paths.output_dir}
  sweep:
    dir: ${paths.output_root}/multirun/${experiment_name}
    subdir: ${hydra.job.num}
  job:
    chdir: false

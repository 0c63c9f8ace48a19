# @package _global_
# Root config of train.py (lightning-hydra-template style). Pick a stage and a task:
#   python train.py stage=localizer env=pusht      (then stage=primary, stage=lrm; or stage=all for the chain)
#   python train.py experiment=pusht_cpu stage=all
#   python train.py stage=all debug=smoke           (seconds; makes its own tiny Wall dataset)
# Order matters: later entries override earlier ones; experiment and debug come last.
defaults:
  - _self_
  - env: pusht
  - data: default
  - encoder: dinov2
  - model: ddpwm
  # scale=cpu: what every *_cpu experiment shares (conf/scale/cpu.yaml); before the stage, whose own settings win
  - scale: null
  - stage: localizer
  - trainer: default
  - logger: tensorboard
  - callbacks: default
  - experiment: null
  # a stage's settings at one scale, over the experiment's: conf/stage_scale/<stage>_<scale>.yaml (encoder_cpu)
  - optional stage_scale@_global_: ${stage}_${scale}
  # a scale sizes the model of each kind: conf/model_scale/<scale>_<model>.yaml (e.g. cpu_dense)
  - optional model_scale@model: ${scale}_${model}
  # a stage's settings for one task: conf/stage_env/<stage>_<env>.yaml (e.g. encoder_pointmaze)
  - optional stage_env@_global_: ${stage}_${env}
  - debug: null
  # debug=smoke also shrinks the model of whatever kind the stage uses: conf/debug_model/<debug>_<model>.yaml
  - optional debug_model@model: ${debug}_${model}

# outputs/<experiment_name>/<stage>: the stages of one experiment sit side by side, so a stage finds the
# previous stage's best checkpoint without being told.
experiment_name: ${env.name}
tags: [dev]
seed: 42
torch_threads: null     # torch.set_num_threads for this run (null: torch's default)
train: true
# "last" resumes this stage from <output_dir>/checkpoints/last.ckpt, in the same folder and logger run
ckpt_path: null
# previous-stage checkpoint to load and freeze; null = best checkpoint of that stage in this experiment
init_from: null
# encoder checkpoint for encoder=pretrained (python train.py stage=encoder writes <output_dir>/encoder.pt)
ckpt: null

optimizer:
  _target_: torch.optim.AdamW
  _partial_: true
  lr: 7.0e-4
  weight_decay: 0.01
# constant learning rate (paper Table: "Learning Rate Scheduler: Constant"); a _partial_ LR scheduler may go here
scheduler: null

# The stage's LightningModule: conf/stage/<stage>.yaml sets module._target_ and the stage's own arguments;
# everything a checkpoint must record to rebuild the model comes from here.
module:
  _recursive_: false
  model: ${model}
  encoder: ${encoder}
  settings:
    env_id: ${env.id}
    frameskip: ${data.frameskip}
    num_hist: ${data.num_hist}
    action_dim: ${env.action_dim}   # one env action; a model step is frameskip x this
    proprio_dim: ${env.proprio_dim}
  optimizer: ${optimizer}
  scheduler: ${scheduler}
  init_from: ${init_from}
  experiment_dir: ${paths.experiment_dir}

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

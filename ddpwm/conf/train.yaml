# Root config of train.py (lightning-hydra-template style): the world-model stages. Pick a stage and a task:
#   python train.py stage=localizer env=pusht      (then stage=primary, stage=lrm; or stage=all for the chain)
#   python train.py experiment=pusht_cpu stage=all  (after python pretrain.py experiment=pusht_cpu)
#   python train.py stage=all debug=smoke           (seconds; makes its own tiny dataset)
# Each group below is one folder of ddpwm/conf; README.md ("Configuration") says what each sets. Order matters:
# later entries override earlier ones; experiment and debug come last, the command line after them.
defaults:
  - common              # run folder, seed, resume, optimizer, the module's common arguments (shared with pretrain.yaml)
  - _self_
  - env: pusht
  - data: default
  - encoder: dinov2
  - model: default      # the three model kinds (model.ddpwm, model.dense, model.decoder) at the paper's sizes
  - stage: localizer
  - trainer: default
  - logger: tensorboard
  - callbacks: default
  - experiment: null    # a task at a scale: <task> (paper) or <task>_cpu; sets data, epochs, encoder, model sizes
  - debug: null         # smoke: any run shrunk to seconds

# previous-stage checkpoint to load and freeze; null = best checkpoint of that stage in this experiment
init_from: null
# a checkpoint of the same stage to start its trained modules from (DDP-WM stages; null = fresh initialisation),
# e.g. fine-tuning a one-step primary with rollout.steps=3: init_from=<localizer ckpt> warm_start=<primary ckpt>
warm_start: null
# encoder checkpoint for encoder=ssl (pretrain.py writes outputs/<experiment_name>/encoder/encoder.pt)
ckpt: null

# multi-step (rollout) training of the primary, lrm and dense stages (ddpwm/training/ddpwm_stages.py and
# dense_stage.py): steps 1 = one step ahead with teacher forcing (the reference); n > 1 unrolls each window n steps
# on the model's own predictions and trains on the mean of the n losses (windows of num_hist + n frames); detach:
# cut the gradient at each fed-back frame
rollout:
  steps: 1
  detach: false

# learning rate per model kind, null = optimizer.lr (7e-4, the DDP-WM release's, for every stage). DINO-WM trains
# its predictor at 5e-4 and its decoder at 3e-4: lr.dense=5e-4 lr.decoder=3e-4 (not the default until measured)
lr:
  ddpwm: null
  dense: null
  decoder: null

module:
  model: ${model.ddpwm}   # the model this stage trains: DDP-WM's stages; conf/stage/{dense,decoder}.yaml pick theirs
  lr: ${lr.ddpwm}         # and its learning rate (conf/stage/{dense,decoder}.yaml: lr.dense, lr.decoder)
  init_from: ${init_from}
  experiment_dir: ${paths.experiment_dir}

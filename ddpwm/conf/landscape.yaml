# Root config of `python -m ddpwm.analysis.landscape`: an encoder's cost landscape on a task.
#   python -m ddpwm.analysis.landscape env=wall encoder=ssl ckpt=outputs/wall/encoder/encoder.pt
defaults:
  - _self_
  - env: wall
  - encoder: ssl

# checkpoint of encoder=ssl (short form of encoder.ckpt=...)
ckpt: null
seed: 0
image_size: ${env.kwargs.image_size}   # render size; every encoder resizes to its own input size
num_states: 240                    # pool of states from the task's start/goal sampler
num_pairs: 2000                    # (state, goal) pairs drawn from the pool, for the Spearman correlation
num_probes: 240                    # pairs also probed one step closer to the goal, for flat_share
num_transitions: 96                # data-policy model steps, for change_share (Fig. 1b)
eps: 0.01                          # relative cost drop below which a probe counts as flat
change_threshold: 0.02             # pixel change in [0, 1] that marks a patch as changed
# the planning cost's proprio term (the `planning` metrics): alpha = its weight (a number, or `task` for
# env.planner.alpha; null = not measured), stats_data = the training dataset whose split z-scores the proprio
alpha: null
stats_data: null
batch_size: 64
num_threads: null
# compared with the selected encoder: pixels, random (DINOv2 architecture, random weights), dinov2 (when present)
baselines: [pixels, random, dinov2]
pixels: {kind: pixels, image_size: 64, patch_size: 8}
output: ${abspath:outputs}/landscape/${env.name}.json
# a results file (e.g. docs/results/landscape.json) to add one record per measured encoder to (ddpwm.utils.results);
# record_seed / record_minutes: the selected encoder's pretraining seed and minutes
record: null
record_seed: null
record_minutes: null
record_encoder: null               # the selected encoder's name in the records (null: its own, e.g. ssl-vit-64px-p8-d96x3)

# per task: the state dims whose Euclidean distance is the "true distance", a far pair's minimum distance and
# the probe step towards the goal (one model step of the data policy, roughly), in state units. Deformable
# tasks: `distance` names the env.eval_state metric instead, and probe_step is the fraction of the way from the
# state's particles to the goal's
tasks:
  wall: {position_dims: [0, 1], far: 12.0, probe_step: 2.0}
  pointmaze: {position_dims: [0, 1], far: 1.0, probe_step: 0.1}
  pusht: {position_dims: [0, 1, 2, 3], far: 100.0, probe_step: 10.0, parts: {agent: [0, 1], block: [2, 3]}}
  rope: {distance: chamfer, far: 0.5, probe_step: 0.2}
  granular: {distance: chamfer, far: 0.5, probe_step: 0.2}
task: ${tasks.${env.name}}

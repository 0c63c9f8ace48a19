# Root config of plan.py: closed-loop MPC evaluation of a world-model checkpoint.
#   python plan.py ckpt=PATH                                     # task and image size from the checkpoint
#   python plan.py ckpt=PATH eval.episodes=50 planner=gradient
#   python plan.py ckpt=PATH env=pusht dataset=DATA/pusht_val    # Push-T goals from held-out trajectories
#   python plan.py ckpt=PATH eval.cost_mask.enabled=false        # the cost-mask ablation
#   python plan.py ckpt=PATH eval.proprio_space=zscore           # the proprio term in z-scored units, not the embedding's
defaults:
  - _self_
  - eval: default         # seeds, budgets, cost, videos (conf/eval/default.yaml, shared with callbacks=mpc_eval)
  - env: null             # null = the checkpoint's task: conf/env/<task>.yaml rendering at the checkpoint's image_size
  - planner: cem

ckpt: ???                 # a stage checkpoint that can plan: lrm (DDP-WM), primary (naive sparse), dense (DINO-WM)
decoder_ckpt: null        # a decoder-stage checkpoint: adds the decoded imagined frames to the videos
# held-out trajectories (a folder of *.mcap shards) for goal_horizon tasks (Push-T): goals replay a segment of
# them; null = env.sample_start_goal. A missing path, or a dataset given to a task that does not use one
# (wall, pointmaze, rope, granular), is an error rather than silently ignored
dataset: null
# training trajectories (a folder of *.mcap shards) whose action sequences CEM draws planner.prior_fraction of
# its samples from (ddpwm.planning.prior); never the goals' dataset=. null = none (needs planner.prior_fraction=0)
action_prior: null
# with action_prior: each decision draws from the sequences whose start frames (14 x 14 thumbnails) are this many
# nearest the observed frame; null = from all of them
action_prior_neighbours: null
# model steps of a goal segment replayed from dataset= (sets env.goal_horizon, also on the checkpoint's env);
# null = the env config's (5 for pusht, null = env.sample_start_goal elsewhere), e.g. Wall data goals: goal_horizon=5
goal_horizon: null
device: cpu
# an interrupted run continues where it stopped when run again into the same folder (hydra.run.dir=<its folder>):
# its progress.json keeps the finished episodes; another checkpoint or other settings there are refused;
# false plans every episode again
resume: true
# a results file (e.g. docs/results/planning.json) to add this evaluation's record to (ddpwm.utils.results:
# task, setting, model, seed, episodes, successes, final_distance, decision_s, k); record_seed: the model's
# training seed
record: null
record_seed: null
record_setting: null      # the record's protocol name (required with record), e.g. demo (docs/reproduction.md)
record_variant: null      # a change to the model against the setting's default, e.g. rollout3 (null: none)

hydra:
  run:
    dir: outputs/plan/${plan_task:${oc.select:env.name,null},${ckpt}}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: outputs/plan/multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false

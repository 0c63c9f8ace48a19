# Root config of plan.py: closed-loop MPC evaluation of a world-model checkpoint.
#   python plan.py ckpt=PATH env=pusht episodes=50
#   python plan.py ckpt=PATH env=pusht dataset=DATA/pusht_val      # Push-T goals from held-out trajectories
#   python plan.py ckpt=PATH env=wall cost_mask.enabled=false      # the cost-mask ablation
defaults:
  - _self_
  - env: ???
  - planner: cem

ckpt: ???                 # a stage checkpoint that can plan: lrm (DDP-WM), primary (naive sparse), dense (DINO-WM)
decoder_ckpt: null        # a decoder-stage checkpoint: adds the decoded imagined rollout to the videos
# held-out trajectories (a folder of *.mcap shards) for goal_horizon tasks (Push-T): goals replay a segment of
# them; null = env.sample_start_goal. A missing path, or a dataset given to a task that does not use one
# (wall, pointmaze, rope, granular), is an error rather than silently ignored
dataset: null
episodes: null            # an integer >= 1; null = env.eval_episodes (50 planar, 10 rope/granular); 0 is an error
seed: 99                  # DINO-WM: seed 99, episode n uses seed * n + 1
step_budget: null         # env steps per episode, an integer >= 1; null = env.planner.step_budget; 0 is an error
n_exec: 5                 # model steps executed per decision (DINO-WM executes all 5 planned)
history: 1                # observed frames given to the model (DINO-WM: 1, the current frame)
alpha: null               # proprio weight of the cost; null = env.planner.alpha
cost_mask:                # sparse MPC cost mask (Eq. 4)
  enabled: true
  threshold: 0.1          # sqrt(mean ||delta rgb||^2) per patch, RGB in [0, 1]
  dilation: 1             # patches
batch_episodes: 10        # episodes planned at once (episodes x samples in one rollout)
max_rollout_batch: 1500   # rows per rollout call, a memory bound (estimate: a dense Push-T step at 1500 rows holds ~7 GB of MLP activations); null = one call
record_videos: 3          # the first this many episodes get a video
device: cpu
progress: true

hydra:
  run:
    dir: outputs/plan/${env.name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: outputs/plan/multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false

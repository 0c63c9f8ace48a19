# The settings of one closed-loop MPC evaluation (ddpwm.planning.config.EvalConfig), written once: plan.py
# composes this node as `eval` (python plan.py ckpt=PATH eval.episodes=10), the training callback as
# `callbacks.mpc_eval.eval` (conf/callbacks/mpc_eval.yaml, which overrides a few values).
_target_: ddpwm.planning.config.EvalConfig
episodes: null            # an integer >= 1; null = env.eval_episodes (50 planar, 10 rope/granular); 0 is an error
seed: 99                  # DINO-WM: seed 99, episode n uses seed * n + 1
step_budget: null         # env steps per episode, an integer >= 1; null = env.planner.step_budget; 0 is an error
n_exec: 5                 # model steps executed per decision (DINO-WM executes all 5 planned)
redraw_solved: true       # an instance whose start already meets its goal is drawn again (DINO-WM keeps it: false)
context_frames: 1         # observed frames given to the model at each decision (DINO-WM: 1, the current frame)
alpha: null               # proprio weight of the cost; null = env.planner.alpha
proprio_space: embedding  # that term between the learned proprio embeddings (DINO-WM) | zscore: between the z-scored proprio they encode
proprio_dims: null        # with zscore: the components compared (null = all), e.g. [0, 1] = Push-T's agent position
cost_mask:                # sparse MPC cost mask (Eq. 4)
  enabled: true
  threshold: 0.1          # sqrt(mean ||delta rgb||^2) per patch, RGB in [0, 1]
  dilation: 1             # patches
  norm: masked            # the masked error divided by the masked patches |M|; all: by N (Eq. 4 as written)
batch_episodes: 10        # episodes planned at once (episodes x samples in one rollout)
dtype: auto               # the model's inference precision: auto (bf16 on CUDA and on CPUs with AMX/AVX512-BF16, else fp32) | fp32 | bf16 (accuracy: docs/benchmarks.md)
max_rollout_batch: 1500   # rows per rollout call, a memory bound (estimate: a dense Push-T step at 1500 rows holds ~7 GB of MLP activations); null = one call
record_videos: 3          # the first this many episodes get a video (real | goal | decoded imagined frame)
video_fps: 10
progress: true            # tqdm bars; false: one log line per finished episode instead

# The default callbacks plus the scheduled closed-loop MPC evaluation:  python train.py stage=lrm callbacks=mpc_eval
# Runs on the stages that can plan (lrm, primary as naive sparse, dense); inert on the others or with enabled=false.
# Its settings are plan.py's (conf/eval/default.yaml as `eval`, conf/planner/cem.yaml as `planner`), made smaller:
# a training-time signal, not the paper number.
defaults:
  - default
  - /eval@mpc_eval.eval: default
  - /planner@mpc_eval.planner: cem
  - _self_
mpc_eval:
  _target_: ddpwm.callbacks.mpc_eval.MPCEvalCallback
  enabled: true
  every_n_epochs: 10
  eval:
    episodes: 5
    step_budget: ${env.planner.step_budget}   # env steps per episode
    alpha: ${env.planner.alpha}
    batch_episodes: 5
    max_rollout_batch: null
    record_videos: 1              # the first episode is logged as a video
    progress: false
  planner:                        # plan.py's CEM has 300 samples, 30 elites, env.planner.iterations
    num_samples: 100
    num_elites: 10
    iterations: 5
  env_kwargs: ${env.kwargs}
  worker: main                    # main | spawn (the env in one spawned worker process)

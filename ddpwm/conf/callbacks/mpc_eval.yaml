# The default callbacks plus the scheduled closed-loop MPC evaluation:  python train.py stage=lrm callbacks=mpc_eval
# Runs on the stages that can plan (lrm, primary as naive sparse, dense); inert on the others or with enabled=false.
defaults:
  - default
  - _self_
mpc_eval:
  _target_: callbacks.mpc_eval.MPCEvalCallback
  enabled: true
  every_n_epochs: 10
  episodes: 5                     # seeded as plan.py: episode n uses seed * n + 1
  seed: 99
  step_budget: ${env.planner.step_budget}   # env steps per episode
  n_exec: 5
  alpha: ${env.planner.alpha}
  cost_mask: {enabled: true, threshold: 0.1, dilation: 1}
  planner:                        # smaller than plan.py's (300 samples): a training-time signal, not the paper number
    _target_: ddpwm.planning.cem.CEMPlanner
    horizon: 5
    num_samples: 100
    num_elites: 10
    iterations: 5
    seed: ${seed}
  env_kwargs: ${env.kwargs}
  batch_episodes: 5
  record_videos: 1                # the first episode is logged as a video
  worker: main                    # main | spawn (the env in one spawned worker process)
  video_fps: 10

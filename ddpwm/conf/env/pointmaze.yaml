# PointMaze U-maze (pymunk), DINO-WM settings: frameskip 5, history 3, alpha 0, 10 CEM iterations.
name: pointmaze
id: ddpwm/PointMaze-v0
kwargs: {image_size: 224}
action_dim: 2
proprio_dim: 4
state_dim: 4
frameskip: 5
num_hist: 3
episode_length: 100
eval_episodes: 50
goal_horizon: null     # random start and goal states
planner: {iterations: 10, alpha: 0.0, step_budget: 100}
# Encoder pretraining on this task (pretrain.py; the other tasks keep pretrain.yaml's settings). The ball moves
# fast: windows one env step apart give the contrastive term learnable positives. The sparse term, applied from
# the start, keeps the agent's coordinate from forming, so it waits until tc has put the coordinate into the
# tokens (step 400), ramps to weight 2 by step 600, and covers frame pairs up to 5 apart: one model step of the
# landscape (frameskip 5), where one-frame sparsity did not carry over. Measurements: docs/encoder.md (PointMaze).
pretrain: {frameskip: 1, sparse_weight: 2.0, sparse_start_step: 400, sparse_ramp_steps: 200, sparse_max_offset: 5}

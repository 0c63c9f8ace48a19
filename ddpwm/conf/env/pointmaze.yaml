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

# Rope (Taichi MLS-MPM), DINO-WM settings: frameskip 1, history 1, 10 CEM iterations, Chamfer distance.
name: rope
id: ddpwm/Rope-v0
kwargs: {image_size: 224}
action_dim: 4          # pusher start xy, end xy (table units)
proprio_dim: 2
state_dim: 800         # 400 particles x 2 (particles_across 4); set by the env from its particle count
frameskip: 1
num_hist: 1
episode_length: 5
eval_episodes: 10
goal_horizon: null
planner: {iterations: 10, alpha: 0.0, step_budget: 5}

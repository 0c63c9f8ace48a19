# Granular (Taichi MLS-MPM), DINO-WM settings: frameskip 1, history 1, 30 CEM iterations, Chamfer distance.
name: granular
id: ddpwm/Granular-v0
kwargs: {image_size: 224}
action_dim: 4
proprio_dim: 2
state_dim: 2048        # 1024 particles x 2 (particles_per_side 32); set by the env from its particle count
frameskip: 1
num_hist: 1
episode_length: 5
eval_episodes: 10
goal_horizon: null
planner: {iterations: 30, alpha: 0.0, step_budget: 5}

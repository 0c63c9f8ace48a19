# Wall (NumPy), DINO-WM settings: frameskip 5, history 1, alpha 1, 10 CEM iterations.
name: wall
id: ddpwm/Wall-v0
kwargs: {image_size: 224, random_wall: false}
action_dim: 2
proprio_dim: 2
state_dim: 4          # dot xy + the layout (wall_x, door_y), so a state fixes the scene
frameskip: 5
num_hist: 1
episode_length: 50
eval_episodes: 50
goal_horizon: null
planner: {iterations: 10, alpha: 1.0, step_budget: 50}

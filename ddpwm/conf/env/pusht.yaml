# Push-T (pymunk), DINO-WM settings: frameskip 5, history 3, alpha 1, 30 CEM iterations.
name: pusht
id: ddpwm/PushT-v0
kwargs: {image_size: 224}
action_dim: 2          # per env step; a model step is frameskip * action_dim = 10
proprio_dim: 4
state_dim: 7
frameskip: 5
num_hist: 3
episode_length: 200    # env steps per collected episode (DINO-WM's data: 100-300)
eval_episodes: 50
goal_horizon: 5        # Push-T goals: replay frameskip * goal_horizon = 25 actions of a held-out episode
planner: {iterations: 30, alpha: 1.0, step_budget: 50}

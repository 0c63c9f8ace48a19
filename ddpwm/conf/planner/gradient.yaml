# Gradient descent on the action sequences through the world model (Adam), best of num_samples restarts.
_target_: ddpwm.planning.cem.GradientPlanner
horizon: 5
num_samples: 16
iterations: 100
lr: 0.1
init_std: 1.0
seed: ${..eval.seed}          # its default generator; the evaluator gives each episode its own (seed * n + 1)

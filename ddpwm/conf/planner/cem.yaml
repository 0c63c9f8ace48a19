# Cross-Entropy Method (paper Algorithm 1) with DINO-WM's settings; iterations per task from conf/env.
_target_: ddpwm.planning.cem.CEMPlanner
horizon: 5
num_samples: 300
num_elites: 30
iterations: ${env.planner.iterations}
init_std: 1.0
keep_elites: 0                # iCEM's elite carry-over: the best this many of an iteration join the next (0 = off)
noise_beta: 0.0               # iCEM's colored noise: draws correlated in time with a 1 / f^beta spectrum (0 = white)
noise_substeps: ${env.frameskip}   # env actions in one model-step action: colored over env steps, not model steps
prior_fraction: 0.0           # this share of each iteration's samples drawn from the data's own action sequences (plan.py action_prior=; 0 = off)
prior_iterations: null        # the iterations that draw them: the first N (null = all)
return_best: false            # return the cheapest sequence scored instead of the final mean (false: DINO-WM)
seed: ${..eval.seed}          # its default generator; the evaluator gives each episode its own (seed * n + 1)

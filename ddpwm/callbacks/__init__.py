"""Lightning callbacks: the scheduled closed-loop MPC evaluation (``mpc_eval``, ddpwm/conf/callbacks/mpc_eval.yaml)."""

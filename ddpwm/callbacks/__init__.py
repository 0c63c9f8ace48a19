"""Lightning callbacks: the scheduled closed-loop MPC evaluation (``mpc_eval``, conf/callbacks/mpc_eval.yaml)."""

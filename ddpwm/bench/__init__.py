"""The benchmarks of every layer (``python -m ddpwm.bench.<name>``): the top layer, which nothing in the library
imports (``tests/test_layering.py``).

``flops``: FLOPs of one forward per sample, per DDP-WM part and for the dense baseline (Table 2).
``throughput``: single-step samples/s, DDP-WM vs dense, fp32, the bf16 fast path and bf16 autocast (Table 3).
``planning``: MPC decision time, DDP-WM vs dense, one CEM plan (Table 4).
``official``: ours against the official DDP_Predictor and DINO-WM's ViTPredictor, imported from release checkouts.
``accuracy``: the bf16 fast path's token error against fp32 (the guard of ``eval.dtype``).
``training``: training samples/s of every stage at the Push-T paper config.
``data``: windows/s the DataModule serves (feature cache, frame cache, MCAP decode) and collection episodes/s.
``envs``: env steps/s of the planar tasks; ``mpm``: kernel compile time and steps/s of the MPM tasks.
``report``: renders ``docs/benchmarks.md`` from the records in ``docs/results/bench/`` (``--check`` compares).
``gpu.sh``: the same benchmarks on one CUDA GPU at the paper's Table 3 / 4 settings.
``common``: paper-scale models, synthetic inputs and the pinned changed-patch count they share.
"""

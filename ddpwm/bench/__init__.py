"""The benchmarks of every layer (``python -m ddpwm.bench.<name>``): the top layer, which nothing in the library
imports (``tests/test_layering.py``).

``flops``: FLOPs of one forward per sample, per DDP-WM part and for the dense baseline (Table 2).
``throughput``: single-step samples/s, DDP-WM vs dense, fp32 and bf16 autocast (Table 3).
``planning``: MPC decision time, DDP-WM vs dense, one CEM plan (Table 4).
``training``: training samples/s of every stage at the Push-T paper config.
``data``: windows/s the DataModule serves (feature cache, frame cache, MCAP decode) and collection episodes/s.
``envs``: env steps/s of the planar tasks; ``mpm``: kernel compile time and steps/s of the MPM tasks.
``report``: runs flops, throughput, planning and training and writes the dated page (``docs/benchmarks.md``).
``common``: paper-scale models, synthetic inputs and the pinned changed-patch count they share.
"""

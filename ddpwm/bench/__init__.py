"""Efficiency benchmarks of the paper's Section 4.2 (``python -m ddpwm.bench.<name>``).

``flops``: FLOPs of one forward per sample, per DDP-WM part and for the dense baseline (Table 2).
``throughput``: single-step samples/s, DDP-WM vs dense, fp32 and bf16 autocast (Table 3).
``report``: runs the efficiency measurements (and the planning / training benchmarks of the other parts
where present) and writes the dated ``docs/benchmarks.md``.
"""

# Lightning DDP: one process per device (GPUs, or CPU processes with trainer.accelerator=cpu).
# Multi-node: trainer.num_nodes=N under a cluster launcher (SLURM / torchrun set the ranks).
defaults:
  - default
  - _self_
strategy: ddp
accelerator: auto
devices: 2
num_nodes: 1
sync_batchnorm: false
use_distributed_sampler: true

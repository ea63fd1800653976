# Every visible GPU of this node with DistributedDataParallel (multi-node: add num_nodes=N and
# launch with torchrun or SLURM's srun; Lightning reads the cluster environment).
defaults:
  - cpu
  - _self_
accelerator: gpu
devices: -1
strategy: ddp
num_nodes: 1

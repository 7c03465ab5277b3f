# Overlay for multi-process / multi-GPU / multi-node training; put it after a full config:
#   python scripts/fit.py --config configs/paper.yaml --config configs/ddp.yaml
# One process per device; Lightning starts them itself on one machine. For several machines,
# launch one copy per node with torchrun (--nnodes, --node_rank, --master_addr) or under SLURM
# (srun, with --ntasks-per-node equal to trainer.devices); see the README.
# Metrics are averaged over processes (sync_dist); figures are drawn by rank 0 only. The batch
# (all primitives by default) is split across processes by the distributed sampler.
# trainer.test splits the test sequences over the processes and pools every sequence once:
# its scores are one process's (docs/scaling.md).
trainer:
  accelerator: auto             # gpu where available; on CPU-only machines DDP runs over gloo
  strategy: ddp
  devices: 2                    # processes (GPUs) per node
  num_nodes: 1                  # machines

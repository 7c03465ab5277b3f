# Overlay after quick_dec16.yaml (quick.yaml until December 16): its training, on the schedule it had when
# this overlay was run (batches of 8, lr 0.005, 1200 epochs), plus the two aids that gave the best
# cross-modal recall then, and ERS that infers only the observed pathway's states (docs/results.md,
# "Where the two pathways meet"):
#   python scripts/fit.py --config configs/quick_dec16.yaml --config configs/recall.yaml
trainer:
  max_time: "00:00:26:00"        # the aids cost about a fifth more per epoch than quick.yaml
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: runs
      name: recall
  max_epochs: 1200               # the schedule of its documented run (quick.yaml's before December 15)
model:
  class_path: pvmdnn.lightning_module.PVMDNNModule
  init_args:
    optimizer:
      class_path: torch.optim.Adam
      init_args:
        lr: 0.005
    lr_scheduler:
      class_path: torch.optim.lr_scheduler.CosineAnnealingLR
      init_args: {T_max: 1200, eta_min: 0.0001}
    teacher_forcing_epochs: 600
    pathway_swap: 0.25           # a quarter of the sequences switch one pathway to another primitive mid-sequence
    slow_state_penalty: 0.01     # keeps P_S out of the tanh's flat tails (it saturates without it)
    ers:                         # make fit's cheap settings; each modality's ERS updates its own pathway only
      window: 10
      iterations: 10
      lr: 0.1
      layers: {vision: [VF, VM, VS], motor: [PF, PM, PS]}
data:
  class_path: datamodules.PrimitivesDataModule
  init_args:
    batch_size: 8

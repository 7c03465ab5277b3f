# Overlay after quick_dec16.yaml (quick.yaml until December 16): its schedule before December 15
# (batches of 8, lr 0.005, 1200 epochs, teacher forcing to epoch 600), under which the earlier runs of
# docs/results.md were trained:
#   python scripts/fit.py --config configs/quick_dec16.yaml --config configs/quick_1200.yaml [overrides]
trainer:
  max_epochs: 1200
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
data:
  class_path: datamodules.PrimitivesDataModule
  init_args:
    batch_size: 8

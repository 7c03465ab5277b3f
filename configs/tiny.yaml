# Tiny sizes for tests: a few seconds per run on a CPU.
seed_everything: 0
trainer:
  max_epochs: 30
  accelerator: cpu
  devices: 1
  log_every_n_steps: 1
  check_val_every_n_epoch: 10
  inference_mode: false
  enable_progress_bar: false
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: runs
      name: tiny
  plugins:
    - class_path: pvmdnn.checkpointing.AtomicCheckpointIO   # a kill while saving never breaks last.ckpt
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:                 # last.ckpt every epoch (resume with --ckpt_path last) and the best
        monitor: train/loss      # the paper validates on its training primitives: train/loss is that loss
        mode: min
        save_last: true
        save_top_k: 1
        every_n_epochs: 1
        save_on_train_epoch_end: true
        filename: "best-{epoch}"
model:
  class_path: pvmdnn.lightning_module.PVMDNNModule
  init_args:
    visual:
      channels: [2, 3, 4]
      tau: [2.0, 4.0, 8.0]
      kernels: [5, 4, 5]
      strides: [1, 2, 2]
      recurrent_kernel: 2
    proprio:
      units: [8, 6, 4]
      tau: [2.0, 4.0, 8.0]
    optimizer:
      class_path: torch.optim.Adam
      init_args:
        lr: 0.01
    image_log_every_n_epochs: 10
data:
  class_path: datamodules.SequenceDataModule
  init_args:
    train_path: null
test_after_fit: false

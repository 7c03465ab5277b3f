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
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor   # lr-Adam in TensorBoard
    - class_path: callbacks.ClosedLoopCheckpoint   # a ModelCheckpoint ranking only epochs with teacher forcing off
      init_args:                 # best-<epoch>.ckpt: trainer.test after fit scores it
        monitor: train/epoch_loss   # the paper validates on its training primitives: this is that loss
        mode: min
        save_top_k: 1
        every_n_epochs: 1
        save_on_train_epoch_end: true
        filename: "best-{epoch}"
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:                 # last.ckpt after every epoch, overwritten (resume with --ckpt_path last)
        filename: last
        save_top_k: 1            # with no monitor: keep the newest only
        every_n_epochs: 1
        save_on_train_epoch_end: true
        enable_version_counter: false
    - class_path: callbacks.GenerationCheck
      init_args: {every_n_epochs: 1, num_pictures: 2}
    - class_path: callbacks.InitialStatePCA
      init_args: {every_n_epochs: 1}
    - class_path: callbacks.ERSEvaluation
      init_args: {every_n_epochs: 2, num_sequences: 1, steps: 20, window: 4, iterations: 2}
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
    lr_scheduler:                # lr from 0.01 down to 0.001 over 40 epochs, then back up (cosine)
      class_path: torch.optim.lr_scheduler.CosineAnnealingLR
      init_args: {T_max: 40, eta_min: 0.001}
    teacher_forcing: 0.5         # inputs half target, half prediction at first, pure closed loop from epoch 20
    teacher_forcing_epochs: 20
    image_log_every_n_epochs: 10
    ers: {window: 4, iterations: 3, lr: 0.1}
    test_steps: 30
data:
  class_path: datamodules.PrimitivesDataModule
  init_args:                     # 4 short primitives at 24x32: a few seconds to simulate
    data_dir: data
    length: 16
    cycles: 1.5
    onset: 1
    rest: 4
    ramp: 2
    delay: 3
    control_dt: 0.1
    primitives: [L-full-half, R-none-full, B-full-full, B-half-half]
    num_test_sequences: 1
    test_segments: 4
    image_height: 24
    image_width: 32
test_after_fit: true

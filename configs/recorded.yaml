# Train on your own recordings (the layout of the authors' release: vision, motor, idxd), score ERS on a test file.
#   python scripts/fit.py --config configs/recorded.yaml --data.init_args.train_path train.npz \
#       --data.init_args.test_path ers_test.npz
# The paper's network (Table 1) and ERS (W = 30, 50 iterations, Adam lr 0.1); a schedule for a handful of sequences.
seed_everything: 0
trainer:
  max_epochs: 3000               # one batch per epoch when all sequences fit in it: 3000 Adam steps
  accelerator: auto
  devices: 1
  inference_mode: false          # ERS in trainer.test needs gradients
  log_every_n_steps: 10
  check_val_every_n_epoch: 100
  enable_progress_bar: false
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: runs
      name: recorded
  plugins:
    - class_path: pvmdnn.checkpointing.AtomicCheckpointIO   # a kill while saving never breaks last.ckpt
  callbacks:
    - class_path: callbacks.ClosedLoopCheckpoint   # best-<epoch>.ckpt by the closed-loop training loss
      init_args:
        monitor: train/epoch_loss
        mode: min
        save_top_k: 1
        every_n_epochs: 1
        save_on_train_epoch_end: true
        filename: "best-{epoch}"
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:                 # last.ckpt, overwritten (resume with --ckpt_path last)
        filename: last
        save_top_k: 1
        every_n_epochs: 1
        save_on_train_epoch_end: true
        enable_version_counter: false
    - class_path: callbacks.GenerationCheck      # Experiment 1 on every validation epoch
      init_args: {every_n_epochs: 1}
    - class_path: callbacks.InitialStatePCA      # PCA of the learned V_S / P_S initial states
      init_args: {every_n_epochs: 1}
model:
  class_path: pvmdnn.lightning_module.PVMDNNModule
  init_args:
    visual:                      # Table 1, visual pathway
      channels: [4, 8, 12]
      tau: [2.0, 4.0, 8.0]
      kernels: [5, 4, 5]
      strides: [1, 2, 2]
      recurrent_kernel: 2
    proprio:                     # Table 1, proprioceptive pathway
      units: [30, 20, 10]
      tau: [2.0, 4.0, 8.0]
    optimizer:
      class_path: torch.optim.Adam
      init_args:
        lr: 0.001                # the paper's Adam learning rate
    image_log_every_n_epochs: 500
    ers: {window: 30, iterations: 50, lr: 0.1}   # the paper's ERS
data:
  class_path: datamodules.SequenceDataModule
  init_args:
    train_path: null             # your training .npz (vision, motor[, idxd]): set on the command line
    test_path: null              # your ERS test .npz (trainer.test after fit runs when set)
    codec_low: 0.0               # lowest softmax reference angle (degrees)
    codec_high: 120.0            # highest softmax reference angle (degrees)
    codec_width: null            # Gaussian width σ (degrees); null: the file's codec, else fitted from the codes

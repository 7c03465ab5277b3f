# The paper's setting (Hwang et al. 2017): Table 1 sizes, Adam lr 0.001, 40,000 epochs,
# all 16 primitives in one batch, ERS at W=30, 50 iterations, lr 0.1.
seed_everything: 0
trainer:
  max_epochs: 40000
  accelerator: auto
  devices: 1
  inference_mode: false          # optional: ERS in trainer.test leaves inference mode by itself
  log_every_n_steps: 1
  check_val_every_n_epoch: 500
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: runs
      name: paper
  plugins:
    - class_path: pvmdnn.checkpointing.AtomicCheckpointIO   # a kill while saving never breaks last.ckpt
  callbacks:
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
    - class_path: callbacks.GenerationCheck      # Experiment 1 on every validation epoch
      init_args: {every_n_epochs: 1}
    - class_path: callbacks.InitialStatePCA      # Fig. 2c: PCA of the learned V_S / P_S initial states
      init_args: {every_n_epochs: 1}
    - class_path: callbacks.ERSEvaluation        # a cheap Experiment 2 under val/ers/...
      init_args: {every_n_epochs: 4, num_sequences: 1, steps: 120, window: 30, iterations: 10}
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
        lr: 0.001
    image_log_every_n_epochs: 500
data:
  class_path: datamodules.PrimitivesDataModule
  init_args:
    data_dir: data
    length: 80
    val_seed: 0                  # the ERS validation draw; test draws: test_seeds [1, 2, 3]

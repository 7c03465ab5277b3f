# configs/quick.yaml as it was until December 16, 2026 (`make fit`'s config then): the Table-1 network
# on the 16 MuJoCo primitives with shortened training, without the recall recipe that quick.yaml now
# carries. The base of the overlays recall.yaml, recall_vision.yaml and quick_1200.yaml and of the runs of
# docs/results.md dated December 16 or earlier:
#   python scripts/fit.py --config configs/quick_dec16.yaml [--config <overlay>] [overrides]
seed_everything: 0
trainer:
  max_epochs: 900                # about 18 minutes on the 2-core machine's Intel Xeon (docs/results.md)
  max_time: "00:00:20:00"        # stop after 20 minutes whatever the epoch (days:hours:minutes:seconds)
  accelerator: auto
  devices: 1
  inference_mode: false          # ERS in trainer.test needs gradients
  log_every_n_steps: 1
  check_val_every_n_epoch: 50
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: runs
      name: quick
  plugins:
    - class_path: pvmdnn.checkpointing.AtomicCheckpointIO   # a kill while saving never breaks last.ckpt
  callbacks:
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor   # lr-Adam in TensorBoard
    - class_path: callbacks.ClosedLoopCheckpoint   # a ModelCheckpoint ranking only epochs with teacher forcing off
      init_args:                 # the best epoch: best-<epoch>.ckpt (trainer.test after fit scores it)
        monitor: train/loss      # the paper validates on its training primitives: train/loss is that loss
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
      init_args: {every_n_epochs: 2, num_sequences: 1, steps: 60, window: 10, iterations: 5}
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
        lr: 0.0035             # batches of 4: 0.005 / √2
    lr_scheduler:                # cosine from 0.0035 down to 0.0001 at the last epoch
      class_path: torch.optim.lr_scheduler.CosineAnnealingLR
      init_args: {T_max: 900, eta_min: 0.0001}
    image_log_every_n_epochs: 50
    motor_weight: 50.0           # w_P: E_P has 20 units a step against E_V's 3072 pixels (docs/results.md)
    intention_dropout: 0.2       # a fifth of the sequences start one pathway neutral: it must read the other
    teacher_forcing: 0.5         # inputs half target, half prediction at first: breaks E_P's plateau
    teacher_forcing_epochs: 450  # ...falling to 0: pure closed loop, as in the paper, from epoch 450
    ers: {window: 10, iterations: 10, lr: 0.1}   # cheaper than the paper's W=30 / 50 iterations
    test_steps: null                             # every step of the 4 ERS test sequences
    recognition_layers:          # each modality's conditions are recognised on their pathway (docs/results.md)
      vision: [VS, PS]           # the slow layers
      motor: [PF, PM, PS]        # P_S alone settles into one state for every primitive in this run
data:
  class_path: datamodules.PrimitivesDataModule
  init_args:
    data_dir: data
    length: 80
    val_seed: 0
    batch_size: 4                # four Adam steps per epoch (the paper does not say; docs/results.md)

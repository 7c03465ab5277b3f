# The first thing to try: 4 primitives at 24x32 pixels, under 3 minutes on 2 CPU cores with trainer.test;
# the generated frames show the arms (docs/getting_started.md). `pvmdnn-fit --config configs/demo.yaml`
seed_everything: 0
trainer:
  max_epochs: 240                # the schedule is written in epochs: about a minute of training on 2 CPU cores
  max_time: "00:00:10:00"        # a safety stop only: ScheduleCutWarning says so loudly if it cuts training short
  accelerator: cpu
  devices: 1
  log_every_n_steps: 1
  check_val_every_n_epoch: 25
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: runs
      name: demo
  plugins:
    - class_path: pvmdnn.checkpointing.AtomicCheckpointIO   # a kill while saving never breaks last.ckpt
  callbacks:
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor   # lr-Adam in TensorBoard
    - class_path: callbacks.ScheduleCutWarning   # warns if max_time ends training before max_epochs
    - class_path: callbacks.ClosedLoopCheckpoint   # best-<epoch>.ckpt: the lowest closed-loop training loss
      init_args:
        monitor: train/epoch_loss
        mode: min
        save_top_k: 1
        every_n_epochs: 5
        save_on_train_epoch_end: true
        filename: "best-{epoch}"
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:                 # last.ckpt every 10 epochs (resume with --ckpt_path last)
        filename: last
        save_top_k: 1
        every_n_epochs: 10
        save_on_train_epoch_end: true
        enable_version_counter: false
    - class_path: callbacks.GenerationCheck      # Experiment 1: val/gen/* and the generated frames
      init_args: {every_n_epochs: 1, num_pictures: 4}
    - class_path: callbacks.InitialStatePCA      # Fig. 2c: PCA of the learned V_S / P_S initial states
      init_args: {every_n_epochs: 1}
model:
  class_path: pvmdnn.lightning_module.PVMDNNModule
  init_args:
    visual:                      # Table 1's layers with fewer maps
      channels: [4, 8, 8]
      tau: [2.0, 4.0, 8.0]
      kernels: [5, 4, 5]
      strides: [1, 2, 2]
      recurrent_kernel: 2
    proprio:
      units: [20, 12, 8]
      tau: [2.0, 4.0, 8.0]
    optimizer:
      class_path: torch.optim.Adam
      init_args:
        lr: 0.01
    lr_scheduler:                # cosine from 0.01 down to 0.0005 at the last epoch
      class_path: torch.optim.lr_scheduler.CosineAnnealingLR
      init_args: {T_max: 240, eta_min: 0.0005}
    vision_bias_from_data: true  # the first frames predicted are the mean grey, not black
    motor_weight: 20.0           # w_P: E_P has 20 units a step against E_V's 768 pixels
    teacher_forcing: 0.5         # inputs half target, half prediction at first...
    teacher_forcing_epochs: 48   # ...pure closed loop from 1/5 of the schedule on
    image_log_every_n_epochs: 25
    ers: {window: 5, iterations: 4, lr: 0.1}   # cheap ERS for trainer.test
    test_steps: null             # every step of the test sequence
data:
  class_path: datamodules.PrimitivesDataModule
  init_args:                     # 4 primitives of 31 frames at 24x32: seconds to simulate
    data_dir: data
    length: 30
    cycles: 2.0
    onset: 1
    rest: 4
    ramp: 2
    delay: 4
    control_dt: 0.1
    primitives: [L-full-half, R-none-full, B-full-full, B-half-half]
    image_height: 24
    image_width: 32
    num_test_sequences: 1        # one ERS test sequence of 2 primitives
    test_segments: 2
    batch_size: 2                # two Adam steps an epoch
    isolate_renderer: false      # simulate in this process: no child to start (no DataLoader workers fork)
test_after_fit: true

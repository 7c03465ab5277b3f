# The CPU default of `make fit`: Table 1's network on the 16 MuJoCo primitives, a fixed 640-epoch schedule,
# and the training aids and ERS extensions of docs/extensions.md. The paper's own settings: configs/paper.yaml.
seed_everything: 0
trainer:
  max_epochs: 640                # the schedule is written in epochs; the same model on any machine
  max_time: "00:02:00:00"        # a safety stop only: ScheduleCutWarning says so loudly if it cuts training short
  accelerator: auto
  devices: 1
  inference_mode: false          # optional: ERS in trainer.test leaves inference mode by itself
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
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
    - class_path: callbacks.ScheduleCutWarning   # warns if max_time ends training before max_epochs
    - class_path: callbacks.ClosedLoopCheckpoint   # best-<epoch>.ckpt: lowest epoch loss without teacher forcing
      init_args:
        monitor: train/epoch_loss
        mode: min
        save_top_k: 1
        every_n_epochs: 1
        save_on_train_epoch_end: true
        filename: "best-{epoch}"
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:                 # last.ckpt after every epoch (resume with --ckpt_path last)
        filename: last
        save_top_k: 1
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
    proprio:                     # Table 1, proprioceptive pathway, but for P_S's τ
      units: [30, 20, 10]
      tau: [2.0, 4.0, 16.0]      # P_S τ = 16 (paper: 8): a slow layer that holds its state against V_S
    optimizer:
      class_path: torch.optim.Adam
      init_args:
        lr: 0.0035               # batches of 4
    lr_scheduler:                # cosine down to 0.0001 at the last epoch
      class_path: torch.optim.lr_scheduler.CosineAnnealingLR
      init_args: {T_max: 640, eta_min: 0.0001}
    image_log_every_n_epochs: 50
    motor_weight: 50.0           # w_P: E_P has 20 units a step against E_V's 3072 pixels
    intention_dropout: 0.1       # a tenth of the sequences start one pathway from neutral
    teacher_forcing: 0.5         # inputs half target, half prediction at first...
    teacher_forcing_epochs: 320  # ...falling to 0: pure closed loop, as in the paper, from epoch 320
    pathway_swap: 0.5            # half the sequences have one pathway swapped mid-sequence
    aid_pathways:
      pathway_swap: proprioceptive   # the swapped pathway: P must follow V_S back to the primitive
      intention_dropout: both
    slow_state_penalty: 0.01     # keeps P_S out of the tanh's flat tails
    lr_scales:                   # the visual pathway and the initial states learn at 1.43 × lr
      network.visual: 1.43
      network.initial_states: 1.43
    ers:                         # W = 25, at most 10 iterations (paper: 30 / 50)
      window: 25
      iterations: 10
      lr: 0.1
      extensions:                # beyond the paper (docs/extensions.md)
        start_intentions: true   # every condition's first window starts from a mixture of the learned intentions
        vision:                  # ERS on vision
          layers: [VF, VM, VS]   # the states it updates
        motor:                   # ERS on the joints
          layers: [VS, PF, PM, PS]
          start_layers: [PF, PM, PS]       # V_S joins once the window has left t = 0
          subspace: {VS: 32, PM: 8, PS: 6} # V_S, P_M, P_S move along their leading training-run directions
          proposals: true        # a sliding window may jump to a training run's state
        subspace_scale: 2.0      # a subspace step in standard deviations
        subspace_prior: 1.0      # pull towards the nearest training state
        stop_improvement: 0.05  # a window stops once 5 updates improve its error by <= 5 % (docs/ers_convergence.md)
    test_steps: null             # every step of the ERS test sequences
    recognition_layers:          # the layers each modality's conditions are recognised on
      vision: [VS, PS]
      motor: [PF, PM, PS]
data:
  class_path: datamodules.PrimitivesDataModule
  init_args:
    data_dir: data
    length: 80
    val_seed: 0                  # the ERS validation draw; test draws: test_seeds [1, 2, 3]
    batch_size: 4                # four Adam steps per epoch

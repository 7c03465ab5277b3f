# The CPU default for `make fit`: Table-1 network on the 16 MuJoCo primitives, shortened
# training, plus the recall recipe of docs/results.md (P_S τ = 16, proprioceptive swaps, the slow-state
# penalty; see there for what it reaches and why each setting differs from the paper's configs/paper.yaml).
# ERS settings are cheaper than the paper's. Until December 16 quick.yaml lacked the recall recipe:
# that version is configs/quick_dec16.yaml.
seed_everything: 0
trainer:
  max_epochs: 900                # the schedule's length on a machine fast enough for it in 20 minutes; on a slower
                                 # one TimeBudgetSchedule (below) shrinks it to the epochs that fit (docs/results.md)
  max_time: "00:00:20:00"        # stop after 20 minutes whatever the epoch (days:hours:minutes:seconds)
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
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor   # lr-Adam in TensorBoard
    - class_path: callbacks.TimeBudgetSchedule   # the cosine, β's ramp and max_epochs scaled to fit max_time
      init_args: {warmup_epochs: 10, margin: 0.03}
    - class_path: callbacks.ClosedLoopCheckpoint   # a ModelCheckpoint ranking only epochs with teacher forcing off
      init_args:                 # the best epoch: best-<epoch>.ckpt (trainer.test after fit scores it)
        monitor: train/epoch_loss   # the paper validates on its training primitives: this is that loss, over
                                    # the epoch's batches (the last batch's train/loss ranked until December 17)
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
    proprio:                     # Table 1, proprioceptive pathway, but for P_S's τ
      units: [30, 20, 10]
      tau: [2.0, 4.0, 16.0]      # P_S τ = 16, not 8: a slow layer that holds its own state against V_S
    optimizer:
      class_path: torch.optim.Adam
      init_args:
        lr: 0.0035             # batches of 4: 0.005 / √2
    lr_scheduler:                # cosine from 0.0035 down to 0.0001 at the last epoch
      class_path: torch.optim.lr_scheduler.CosineAnnealingLR
      init_args: {T_max: 900, eta_min: 0.0001}
    image_log_every_n_epochs: 50
    motor_weight: 50.0           # w_P: E_P has 20 units a step against E_V's 3072 pixels (docs/results.md)
    intention_dropout: 0.1       # a tenth of the sequences start one pathway neutral (either, aid_pathways): it must
                                 # read the other's intention, so both slow layers' initial states carry it (0.2
                                 # until December 18: Experiment 1's frames 0.02 worse in two paired trainings;
                                 # docs/results.md, section "Jumping to the learned repertoire")
    teacher_forcing: 0.5         # inputs half target, half prediction at first: breaks E_P's plateau
    teacher_forcing_epochs: 450  # ...falling to 0: pure closed loop, as in the paper, from epoch 450
    pathway_swap: 0.5            # half the sequences have their proprioceptive pathway swapped mid-sequence...
    aid_pathways:                # which pathway each aid acts on
      pathway_swap: proprioceptive   # ...(only that one), so it must learn to follow V_S to the sequence's primitive
      intention_dropout: both    # P or V starts neutral, 0.05 each (P only until December 18: P_S's initial
                                 # states then carried no intention; docs/results.md, section "Where the
                                 # intention lives")
    slow_state_penalty: 0.01     # keeps P_S out of the tanh's flat tails (it saturates without it)
    lr_scales:                   # the visual pathway learns at 1.43 × 0.0035 = 0.005: better frames in the
      network.visual: 1.43       # epochs a slow hour gives, where lr 0.005 for every parameter unsettled the
                                 # proprioceptive pathway (docs/results.md, section "A faster visual pathway")
      network.initial_states: 1.43   # and so do all six layers' initial states (section "Starting ERS
                                     # from the learned intentions")
    ers:                         # W = 25, 10 iterations: cheaper than the paper's W = 30 / 50 iterations
      window: 25                 # (20 until December 17: 25 recalls the frames from the joints a little better)
      iterations: 10
      lr: 0.1
      layers:                    # the states each condition's ERS updates
        vision: [VF, VM, VS]     # ERS on vision: the visual pathway; the proprioceptive one follows V_S
        motor: [VS, PF, PM, PS]  # ERS on proprioception: its own pathway and V_S...
      start_layers:              # ...but V_S only once the window has left t = 0, where V_S starts
        motor: [PF, PM, PS]      # neutral and picks the primitive up from P_S, as trained
      subspace:                  # ERS on proprioception moves V_S, P_M and P_S only along their 32, 8 and 6
        motor: {VS: 32, PM: 8, PS: 6}   # leading principal directions in the training primitives' closed-loop
                                 # runs, not unit by unit; P_F stays free (docs/results.md, section "P_M
                                 # and P_S within their training subspaces too")
      subspace_scale: 2.0        # an Adam step of lr moves 2 lr standard deviations along a direction
      subspace_prior: 1.0        # and a penalty pulls each towards the nearest of its training states
      start_intentions: true     # the first W steps start from a softmax-weighted mean of the 16 learned
                                 # intentions, not from u = 0 (docs/results.md, section "Starting ERS from
                                 # the learned intentions")
      proposals:                 # once the window slides, ERS on proprioception may jump to the state of the
        motor: true              # training primitives' closed-loop runs whose own predictions best explain the
                                 # window's joints: a primitive that starts mid-sequence (docs/results.md,
                                 # section "Jumping to the learned repertoire")
    test_steps: null                             # every step of the 4 ERS test sequences
    recognition_layers:          # each modality's conditions are recognised on their pathway (docs/results.md)
      vision: [VS, PS]           # the slow layers
      motor: [PF, PM, PS]        # the pathway these conditions observe (docs/results.md)
data:
  class_path: datamodules.PrimitivesDataModule
  init_args:
    data_dir: data
    length: 80
    seed: 0
    batch_size: 4                # four Adam steps per epoch (the paper does not say; docs/results.md)

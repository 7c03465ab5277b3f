seed_everything: 0
trainer:
  accelerator: auto
  strategy: auto
  devices: 1
  num_nodes: 1
  precision: null
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: runs
      name: quick
      version: null
      log_graph: false
      default_hp_metric: false
      prefix: ''
      sub_dir: null
      comment: ''
      purge_step: null
      max_queue: 10
      flush_secs: 120
      filename_suffix: ''
  callbacks:
  - class_path: lightning.pytorch.callbacks.LearningRateMonitor
    init_args:
      logging_interval: null
      log_momentum: false
      log_weight_decay: false
  - class_path: callbacks.ScheduleCutWarning
  - class_path: callbacks.ClosedLoopCheckpoint
    init_args:
      dirpath: null
      filename: best-{epoch}
      monitor: train/epoch_loss
      verbose: false
      save_last: null
      save_top_k: 1
      save_on_exception: false
      save_weights_only: false
      mode: min
      auto_insert_metric_name: true
      every_n_train_steps: null
      train_time_interval: null
      every_n_epochs: 1
      save_on_train_epoch_end: true
      enable_version_counter: true
  - class_path: lightning.pytorch.callbacks.ModelCheckpoint
    init_args:
      dirpath: null
      filename: last
      monitor: null
      verbose: false
      save_last: null
      save_top_k: 1
      save_on_exception: false
      save_weights_only: false
      mode: min
      auto_insert_metric_name: true
      every_n_train_steps: null
      train_time_interval: null
      every_n_epochs: 1
      save_on_train_epoch_end: true
      enable_version_counter: false
  - class_path: callbacks.GenerationCheck
    init_args:
      every_n_epochs: 1
      num_pictures: 4
  - class_path: callbacks.InitialStatePCA
    init_args:
      every_n_epochs: 1
      layers:
      - VS
      - PS
  - class_path: callbacks.ERSEvaluation
    init_args:
      every_n_epochs: 2
      num_sequences: 1
      steps: 60
      window: 10
      iterations: 5
      lr: null
      conditions: null
  fast_dev_run: false
  max_epochs: 640
  min_epochs: null
  max_steps: -1
  min_steps: null
  max_time: 00:02:00:00
  limit_train_batches: null
  limit_val_batches: null
  limit_test_batches: null
  limit_predict_batches: null
  overfit_batches: 0.0
  val_check_interval: null
  check_val_every_n_epoch: 50
  num_sanity_val_steps: null
  log_every_n_steps: 1
  enable_checkpointing: null
  enable_progress_bar: false
  enable_model_summary: null
  accumulate_grad_batches: 1
  gradient_clip_val: null
  gradient_clip_algorithm: null
  deterministic: null
  benchmark: null
  inference_mode: false
  use_distributed_sampler: true
  profiler: null
  detect_anomaly: false
  barebones: false
  plugins:
  - class_path: pvmdnn.checkpointing.AtomicCheckpointIO
  sync_batchnorm: false
  reload_dataloaders_every_n_epochs: 0
  default_root_dir: null
  enable_autolog_hparams: true
  model_registry: null
model:
  class_path: pvmdnn.lightning_module.PVMDNNModule
  init_args:
    visual:
      channels:
      - 4
      - 8
      - 12
      tau:
      - 2.0
      - 4.0
      - 8.0
      kernels:
      - 5
      - 4
      - 5
      strides:
      - 1
      - 2
      - 2
      recurrent_kernel: 2
    proprio:
      units:
      - 30
      - 20
      - 10
      tau:
      - 2.0
      - 4.0
      - 16.0
    impl: fast
    optimizer:
      class_path: torch.optim.Adam
      init_args:
        lr: 0.0035
        betas:
        - 0.9
        - 0.999
        eps: 1.0e-08
        weight_decay: 0.0
        amsgrad: false
        foreach: null
        maximize: false
        capturable: false
        differentiable: false
        fused: null
        decoupled_weight_decay: false
    lr_scheduler:
      class_path: torch.optim.lr_scheduler.CosineAnnealingLR
      init_args:
        T_max: 640
        eta_min: 0.0001
        last_epoch: -1
    image_log_every_n_epochs: 50
    ers:
      window: 25
      iterations: 10
      lr: 0.1
      modality: vision
      vision_weight: 1.0
      motor_weight: 1.0
      betas:
      - 0.9
      - 0.999
      window_start_activation: context
      unobserved_first_input: prediction
      extensions:
        layers: null
        start_layers: null
        unoptimised_start: null
        subspace: null
        start_intentions: true
        proposals: null
        stop_error: null
        stop_improvement: 0.05
        vision:
          layers:
          - VF
          - VM
          - VS
          start_layers: null
          unoptimised_start: null
          subspace: null
          start_intentions: null
          proposals: null
          stop_error: null
          stop_improvement: null
        motor:
          layers:
          - VS
          - PF
          - PM
          - PS
          start_layers:
          - PF
          - PM
          - PS
          unoptimised_start: null
          subspace:
            VS: 32
            PM: 8
            PS: 6
          start_intentions: null
          proposals: true
          stop_error: null
          stop_improvement: null
        both: null
        subspace_scale: 2.0
        subspace_prior: 1.0
        proposal_candidates: 4
        keep_moments: false
        stop_patience: 5
        budget_ms: null
    test_conditions: null
    test_steps: null
    recognition_layers:
      vision:
      - VS
      - PS
      motor:
      - PF
      - PM
      - PS
    vision_weight: 1.0
    motor_weight: 50.0
    teacher_forcing: 0.5
    teacher_forcing_epochs: 320
    intention_dropout: 0.1
    pathway_reset: 0.0
    pathway_swap: 0.5
    aid_pathways:
      pathway_swap: proprioceptive
      intention_dropout: both
    slow_state_penalty: 0.01
    lr_scales:
      network.visual: 1.43
      network.initial_states: 1.43
    loss_reduction: sum
    lateral_timing: paper
    vision_bias_from_data: false
    dynamics: paper
data:
  class_path: datamodules.PrimitivesDataModule
  init_args:
    data_dir: data
    length: 80
    cycles: 3.0
    delay: 10
    onset: 2
    rest: 8
    ramp: 4
    home_angle: 60.0
    amplitude_full: 50.0
    amplitude_half: 25.0
    shoulder_angle: 85.0
    mapping: mirror
    primitives: null
    image_height: 48
    image_width: 64
    control_dt: 0.05
    demo_kp: 16.0
    learner_kp: 8.0
    dampratio: 1.3
    num_test_sequences: 4
    test_segments: 4
    noise_std: 2.0
    time_jitter: 2.0
    val_seed: 0
    test_seeds: null
    softmax_units: 10
    batch_size: 4
    codec_low: 0.0
    codec_high: 120.0
    codec_width: null
    num_workers: 0
    isolate_renderer: true
test_after_fit: false

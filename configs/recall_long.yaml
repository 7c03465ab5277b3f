# Overlay after quick.yaml: "C-long" of docs/results.md, four times quick.yaml's training with visual
# resets beside its proprioceptive swaps, and ERS at W = 30 (section "Holding V_S back in the first
# window"); on test sequences without the time warp it meets both recall targets (section "Both recall
# targets on one network"). About 1.5 hours on the 2-core machine (some 40 epochs a minute), and 10 minutes
# of trainer.test:
#   python scripts/fit.py --config configs/quick.yaml --config configs/recall_long.yaml
# (the same config as quick_dec16.yaml + recall_vision.yaml + this overlay, the stack it was first run as,
#  but for quick.yaml's TimeBudgetSchedule, which shrinks the schedule only where 3600 epochs miss max_time)
# ("D-long", which recalls the frames from the joints on the default test sequences too: add
#  --model.init_args.pathway_reset 0.5)
trainer:
  max_epochs: 3600               # four times quick.yaml's 900
  max_time: "00:02:05:00"
  check_val_every_n_epoch: 200
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: runs
      name: recall_long
model:
  class_path: pvmdnn.lightning_module.PVMDNNModule
  init_args:
    lr_scheduler:                # the cosine schedule and the teacher forcing stretched to match
      class_path: torch.optim.lr_scheduler.CosineAnnealingLR
      init_args: {T_max: 3600, eta_min: 0.0001}
    teacher_forcing_epochs: 1800
    lr_scales: null              # one lr for every parameter, as documented (quick.yaml's faster visual
                                 # pathway came later)
    intention_dropout: 0.2       # as documented (quick.yaml's 0.1 came later)
    pathway_reset: 0.3           # another 30% of the sequences: the visual pathway reset to neutral mid-sequence,
    aid_pathways: {pathway_swap: proprioceptive, pathway_reset: visual}   # so it must follow P_S back
    ers:                         # W = 30 (the paper's), 10 iterations (make fit's)
      window: 30
      iterations: 10
      lr: 0.1
      layers: {vision: [VF, VM, VS], motor: [VS, PF, PM, PS]}   # ERS on the joints moves V_S too...
      start_layers: {motor: [PF, PM, PS]}                       # ...but only once its window leaves t = 0
      subspace: null                                            # unit by unit, as documented, not in
      subspace_scale: 1.0                                       # quick.yaml's subspace
      subspace_prior: 0.0
      start_intentions: false                                   # from u = 0, as documented
      proposals: false                                          # no jumps to the repertoire (later)

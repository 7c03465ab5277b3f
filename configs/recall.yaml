# Overlay: quick.yaml's training plus the two aids that gave the best cross-modal recall so far, and ERS
# that infers only the observed pathway's states (docs/results.md, "Cross-modal recall"):
#   python scripts/fit.py --config configs/quick.yaml --config configs/recall.yaml
trainer:
  max_time: "00:00:26:00"        # the aids cost about a fifth more per epoch than quick.yaml
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: runs
      name: recall
model:
  class_path: pvmdnn.lightning_module.PVMDNNModule
  init_args:
    pathway_swap: 0.25           # a quarter of the sequences switch one pathway to another primitive mid-sequence
    slow_state_penalty: 0.01     # keeps P_S out of the tanh's flat tails (it saturates without it)
    ers:                         # make fit's cheap settings; each modality's ERS updates its own pathway only
      window: 10
      iterations: 10
      lr: 0.1
      layers: {vision: [VF, VM, VS], motor: [PF, PM, PS]}

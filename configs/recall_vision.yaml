# Overlay after quick_dec16.yaml (quick.yaml until December 16): its training plus the recipe that recalls
# the joints from vision under ERS (docs/results.md, "Recall from vision: swapping only the proprioceptive
# pathway"); today's quick.yaml carries this recipe, with ERS on proprioception moving V_S as well:
#   python scripts/fit.py --config configs/quick_dec16.yaml --config configs/recall_vision.yaml
trainer:
  max_time: "00:00:40:00"        # the same 900 epochs as quick.yaml; the aids cost a little more per epoch
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: runs
      name: recall_vision
model:
  class_path: pvmdnn.lightning_module.PVMDNNModule
  init_args:
    proprio:
      units: [30, 20, 10]
      tau: [2.0, 4.0, 16.0]      # P_S τ = 16, not Table 1's 8: a slow layer that holds its own state against V_S
    pathway_swap: 0.5            # half the sequences have their proprioceptive pathway swapped mid-sequence...
    aid_pathways: proprioceptive # ...(only that one), so it must learn to follow V_S to the sequence's primitive
    slow_state_penalty: 0.01     # keeps P_S out of the tanh's flat tails (it saturates without it)
    ers:                         # W = 20, 10 iterations (the paper: 30, 50): at make fit's W = 10 recall from
      window: 20                 # vision held on one of two seeds, at 20 on both; each modality's ERS updates
      iterations: 10             # its own pathway only
      lr: 0.1
      layers: {vision: [VF, VM, VS], motor: [PF, PM, PS]}

"""P-VMDNN: Predictive Visuo-Motor Deep Dynamic Neural Network (Hwang et al., 2017)."""

from pvmdnn.codec import SoftmaxCodec
from pvmdnn.config import ProprioceptivePathwayConfig, VisualPathwayConfig
from pvmdnn.network import (
    MODES,
    PVMDNN,
    ProprioceptivePathway,
    Rollout,
    State,
    VisualPathway,
    prediction_errors,
)
from pvmdnn.online_ers import OnlineEntrainment, OnlineERS, OnlineStep

__all__ = [
    "MODES",
    "OnlineERS",
    "OnlineEntrainment",
    "OnlineStep",
    "PVMDNN",
    "ProprioceptivePathway",
    "ProprioceptivePathwayConfig",
    "Rollout",
    "SoftmaxCodec",
    "State",
    "VisualPathway",
    "VisualPathwayConfig",
    "prediction_errors",
]
__version__ = "0.1.0"

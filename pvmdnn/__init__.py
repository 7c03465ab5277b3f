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

__all__ = [
    "MODES",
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

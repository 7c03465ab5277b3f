"""P-VMDNN: Predictive Visuo-Motor Deep Dynamic Neural Network (Hwang et al., 2017).

The network (:class:`PVMDNN`) and the error regression scheme (:class:`ErrorRegression`,
:class:`ERSConfig`) import no Lightning. The Lightning pieces, :class:`PVMDNNModule` and the data
modules (:class:`PrimitivesDataModule`, :class:`SequenceDataModule`, :func:`load_sequences`), load
on first use: ``from pvmdnn import PVMDNNModule, PrimitivesDataModule``.
"""

from __future__ import annotations

import importlib
from typing import Any

from pvmdnn.codec import SoftmaxCodec
from pvmdnn.config import ProprioceptivePathwayConfig, VisualPathwayConfig
from pvmdnn.ers import ErrorRegression, ERSConfig, ERSResult, StateSubspace, entrain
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

# name -> module of the attributes imported on first access (they import Lightning)
_LAZY = {
    "PVMDNNModule": "pvmdnn.lightning_module",
    "PVMDNNCLI": "pvmdnn.cli",
    "DataFileError": "datamodules",
    "PrimitivesDataModule": "datamodules",
    "SequenceData": "datamodules",
    "SequenceDataModule": "datamodules",
    "SequenceDataset": "datamodules",
    "load_sequences": "datamodules",
    "save_sequences": "datamodules",
}

__all__ = [
    "MODES",
    "OnlineERS",
    "OnlineEntrainment",
    "OnlineStep",
    "PVMDNN",
    "ERSConfig",
    "ERSResult",
    "ErrorRegression",
    "ProprioceptivePathway",
    "ProprioceptivePathwayConfig",
    "Rollout",
    "SoftmaxCodec",
    "State",
    "StateSubspace",
    "VisualPathway",
    "VisualPathwayConfig",
    "entrain",
    "prediction_errors",
    *_LAZY,
]
__version__ = "0.1.0"


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'pvmdnn' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))

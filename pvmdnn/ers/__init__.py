"""The error regression scheme (ERS, Section II.F) and the sensory-entrainment baselines (IV.B).

* :mod:`pvmdnn.ers.config`: :class:`ERSConfig`, the paper's settings plus one optional ``extensions``
  object, and the checks of ERS inputs.
* :mod:`pvmdnn.ers.engine`: the sliding-window loop (:class:`ErrorRegression`), :class:`ElementAdam`,
  :class:`ERSResult` and :func:`entrain`.
* :mod:`pvmdnn.ers.repertoire`: what ERS can draw on beyond the paper: :class:`StateSubspace`,
  :class:`SubspaceCoordinates`, :class:`IntentionMixture` and the proposals.

The engine imports the repertoire, the repertoire does not import the engine, and both import the config.
"""

from pvmdnn.ers.config import MODALITIES, ERSConfig, Modality, check_inputs, condition_names
from pvmdnn.ers.engine import (
    DEFAULT_RECORD,
    INFERENCE_MODE_MESSAGE,
    ElementAdam,
    ErrorRegression,
    ERSDivergenceError,
    ERSResult,
    ProgressFn,
    entrain,
)
from pvmdnn.ers.repertoire import (
    IntentionMixture,
    StateSubspace,
    SubspaceCoordinates,
    intention_mixture,
    nearest_state_penalty,
    propose,
    start_states,
    subspace_coordinates,
)

__all__ = [
    "DEFAULT_RECORD",
    "INFERENCE_MODE_MESSAGE",
    "MODALITIES",
    "ERSConfig",
    "ERSDivergenceError",
    "ERSResult",
    "ElementAdam",
    "ErrorRegression",
    "IntentionMixture",
    "Modality",
    "ProgressFn",
    "StateSubspace",
    "SubspaceCoordinates",
    "check_inputs",
    "condition_names",
    "entrain",
    "intention_mixture",
    "nearest_state_penalty",
    "propose",
    "start_states",
    "subspace_coordinates",
]

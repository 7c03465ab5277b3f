"""What one time step of Eq. (1)-(4) passes where: the paper's dynamics and the authors' release's.

Declared here once; :class:`~pvmdnn.network.PVMDNN` (``dynamics=``) and the reference step read it.

``paper`` (the default), Eq. (1)-(4) as printed:

* every bottom-up, top-down and lateral input is the neighbouring layer's activation v (y) at t-1
  (P_S's lateral input from V_S at t or t-1 by ``lateral_timing``);
* the initial state of a sequence is u^0 with activations tanh(u^0) ("a typical hyperbolic tangent
  ... for the initial states");
* V_O = tanh(u_O).

``release``, what the first author's TensorFlow 1 release computes (``pvmdnn_model.py``,
``basicPVMDNN.py``: the layer cells return ``LSTMStateTuple(u, activation)`` and the next step unpacks its
first field as the layer's output):

* every bottom-up, top-down and lateral input is the neighbouring layer's **internal state u** at t-1
  (P_S reads V_S at t-1 as well), while the recurrent kernel reads the layer's own activation;
* the initial tuple is ``(1.7159 tanh(2h/3), h)`` for the learned initial state h, so at t = 0 the
  leak and the inter-layer inputs read 1.7159 tanh(2h/3) and the recurrent kernel reads h itself;
* V_O = 1.7159 tanh(2u_O/3) (it can leave [-1, 1]).

The release's visual output, a 5x5 'same' convolution of the zero-padded V_F, is the transposed
convolution of Eq. (1) with the kernel flipped: the importer (:mod:`pvmdnn.tf_import`) flips it, so no
option is needed for it. Only the reference implementation carries ``release``; the fast path
(:mod:`pvmdnn.fast`) hand-writes the paper's dynamics and refuses it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from pvmdnn.states import State


def context_activation(u: Tensor) -> Tensor:
    """LeCun's recommended tanh, Eq. (2)/(4): v = 1.7159 tanh(2u/3)."""
    return 1.7159 * torch.tanh(u * (2.0 / 3.0))


@dataclass(frozen=True)
class Dynamics:
    """The conventions of one time step.

    Attributes:
        name: ``"paper"`` or ``"release"``.
        between_layers: ``"activation"`` (v, y) or ``"internal"`` (u): what a layer passes to its
            neighbours and across the lateral connection.
        lateral_previous: P_S reads V_S at t-1 whatever ``lateral_timing`` says.
        initial_activation: ``"tanh"``: the initial State is (u^0, tanh(u^0)); ``"swapped"``: the release's
            (1.7159 tanh(2h/3), h) for h = u^0.
        vision_output: V_O's activation, ``"tanh"`` or ``"context"`` (1.7159 tanh(2u/3)).
    """

    name: str
    between_layers: str
    lateral_previous: bool
    initial_activation: str
    vision_output: str

    def initial_state(self, u0: dict[str, Tensor]) -> State:
        """The State a rollout starts from, given the initial internal states (learned or optimised)."""
        if self.initial_activation == "swapped":
            return State({k: context_activation(x) for k, x in u0.items()}, dict(u0))
        return State.from_internal(u0)

    def passed(self, state: State) -> dict[str, Tensor]:
        """What each layer passes to the others at the next step: v or u, layer -> tensor."""
        return state.u if self.between_layers == "internal" else state.v

    @property
    def vision_activation(self) -> Callable[[Tensor], Tensor]:
        return context_activation if self.vision_output == "context" else torch.tanh


DYNAMICS: dict[str, Dynamics] = {
    "paper": Dynamics("paper", "activation", False, "tanh", "tanh"),
    "release": Dynamics("release", "internal", True, "swapped", "context"),
}


def dynamics_named(name: str, key: str = "dynamics") -> Dynamics:
    """The :class:`Dynamics` called ``name``; a ValueError naming ``key`` and the choices otherwise."""
    if name not in DYNAMICS:
        raise ValueError(f"{key} must be one of {list(DYNAMICS)}, got {name!r}")
    return DYNAMICS[name]

"""The state and rollout containers and layer names shared by the reference and the fast path.

Layer keys: ``VF, VM, VS`` (visual, maps (C, H, W)) and ``PF, PM, PS`` (proprioceptive, (N,)).
Plain PyTorch; no Lightning import.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import Tensor

VISUAL_LAYERS = ("VF", "VM", "VS")
PROPRIO_LAYERS = ("PF", "PM", "PS")
LAYERS = VISUAL_LAYERS + PROPRIO_LAYERS
SLOW_LAYERS = ("VS", "PS")
FAST_LAYERS = tuple(k for k in LAYERS if k not in SLOW_LAYERS)  # the layers below each pathway's slow one

Mode = Literal["closed", "open", "vision_external", "motor_external"]
MODES: tuple[str, ...] = ("closed", "open", "vision_external", "motor_external")


@dataclass
class State:
    """Internal states u and activations v (y) of every context layer at one time step."""

    u: dict[str, Tensor]
    v: dict[str, Tensor]

    @classmethod
    def from_internal(cls, u: dict[str, Tensor]) -> State:
        """Initial state from u^0: activations are tanh(u^0), as in the paper."""
        return cls(dict(u), {k: torch.tanh(x) for k, x in u.items()})

    @property
    def batch_size(self) -> int:
        return next(iter(self.u.values())).shape[0]

    def detach(self) -> State:
        return State({k: x.detach() for k, x in self.u.items()}, {k: x.detach() for k, x in self.v.items()})


@dataclass
class Rollout:
    """What a rollout returns.

    Attributes:
        vision: V_O^t predictions, (B, T, H, W) in (-1, 1); step t predicts frame t+1.
        motor: P_O^t softmax predictions, (B, T, D, S).
        motor_log: log P_O^t, (B, T, D, S) (numerically safe for the KL loss).
        activations: recorded layer -> v over time, (B, T, *layer_shape).
        internal: recorded layer -> u over time, (B, T, *layer_shape).
        final: the state after the last step (to continue the rollout).
    """

    vision: Tensor
    motor: Tensor
    motor_log: Tensor
    activations: dict[str, Tensor] = field(default_factory=dict)
    internal: dict[str, Tensor] = field(default_factory=dict)
    final: State | None = None

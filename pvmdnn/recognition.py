"""Intention recognition by nearest neighbour on the network's internal activations.

The reference is the closed-loop generation of every training sequence from its learned
initial state u^0 (Experiment 1: the first frame as input, then the network's own
predictions), recorded at chosen layers (default the slow layers V_S and P_S). Each time step
of each training sequence gives one reference row: the activations of the layers, flattened
and concatenated, labelled with the primitive being generated at that step. A query (e.g. the
activations along the optimised ERS trajectory) is labelled with the label of its nearest
reference row (Euclidean distance, :func:`torch.cdist`).

Feature scaling: the layers differ wildly in size and scale (Table 1: V_S has 12x13x9 = 1404
units, P_S has 10), so raw distances would be dominated by V_S. Each feature is therefore
z-scored with the reference's mean and standard deviation (features that are constant in the
reference keep unit scale), and, with ``balance_layers=True`` (default), each layer's block is
further divided by sqrt(number of its features), so that every layer contributes the same
expected squared distance between two independent reference rows (2, whatever its size).

Time convention: row t of a sequence is the state after the step that takes input t (and
predicts frame t+1), the same as :attr:`pvmdnn.ers.ERSResult.activations`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from pvmdnn.network import LAYERS, PVMDNN


@dataclass
class Reference:
    """Labelled, standardised reference activations.

    Attributes:
        features: Standardised reference rows, (M, F).
        labels: Primitive label of every row, (M,) long.
        layers: Layers whose flattened activations are concatenated, in this order.
        layer_sizes: Number of features of each layer.
        mean: Per-feature mean of the raw reference, (F,).
        scale: Per-feature divisor: std (1 where the std vanishes), times sqrt(layer size)
            when the layers are balanced, (F,).
    """

    features: Tensor
    labels: Tensor
    layers: tuple[str, ...]
    layer_sizes: tuple[int, ...]
    mean: Tensor
    scale: Tensor

    @classmethod
    def from_activations(
        cls,
        activations: dict[str, Tensor],
        labels: Tensor | Sequence[int],
        layers: Sequence[str] = ("VS", "PS"),
        balance_layers: bool = True,
    ) -> Reference:
        """Build a reference from recorded activations.

        Args:
            activations: layer -> (N, T, *layer_shape).
            labels: Primitive labels, (N, T) per time step or (N,) per sequence.
            layers: Layers to use.
            balance_layers: Divide each layer's z-scored block by sqrt(its size).
        """
        layers = tuple(layers)
        raw = flatten_features(activations, layers)  # (N, T, F)
        n, t = raw.shape[:2]
        labels = torch.as_tensor(labels, dtype=torch.long, device=raw.device)
        if labels.dim() == 1:
            labels = labels.view(-1, 1).expand(-1, t)
        if tuple(labels.shape) != (n, t):
            raise ValueError(f"labels must be (N,) = ({n},) or (N, T) = ({n}, {t}), got {tuple(labels.shape)}")
        rows = raw.reshape(n * t, -1)  # (M, F)
        mean = rows.mean(0)
        std = rows.std(0, unbiased=False) if rows.shape[0] > 1 else torch.ones_like(mean)
        scale = torch.where(std > 1e-8, std, torch.ones_like(std))
        sizes = tuple(math.prod(activations[k].shape[2:]) for k in layers)
        if balance_layers:
            scale = scale * torch.cat([scale.new_full((m,), math.sqrt(m)) for m in sizes])
        return cls(
            features=(rows - mean) / scale,
            labels=labels.reshape(-1),
            layers=layers,
            layer_sizes=sizes,
            mean=mean,
            scale=scale,
        )

    def transform(self, activations: dict[str, Tensor]) -> Tensor:
        """Standardise query activations layer -> (B, T, *shape) into (B, T, F)."""
        raw = flatten_features(activations, self.layers)
        if raw.shape[-1] != self.mean.shape[0]:
            raise ValueError(f"query has {raw.shape[-1]} features, the reference {self.mean.shape[0]}")
        return (raw.to(self.mean) - self.mean) / self.scale


def flatten_features(activations: dict[str, Tensor], layers: Sequence[str]) -> Tensor:
    """Concatenate the flattened activations of ``layers``: layer -> (B, T, ...) into (B, T, F)."""
    missing = [k for k in layers if k not in activations]
    if missing:
        raise KeyError(f"activations lack layers {missing} (have {sorted(activations)}); record them")
    parts = [activations[k].flatten(2) for k in layers]
    return torch.cat(parts, dim=-1)


def build_reference(
    network: PVMDNN,
    train_vision: Tensor,
    train_motor: Tensor,
    train_index: Tensor | Sequence[int],
    labels: Tensor | Sequence[int],
    layers: Sequence[str] = ("VS", "PS"),
    balance_layers: bool = True,
) -> Reference:
    """Reference activations from the closed-loop generation of the training sequences.

    Every sequence is generated from its learned initial state u^0 with its first frame as
    input and the network's own predictions afterwards (Experiment 1), for T steps.

    Args:
        network: The trained network.
        train_vision: Training frames, (N, T, H, W) (only frame 0 is read).
        train_motor: Training softmax codes, (N, T, D, S) (only frame 0 is read).
        train_index: Index of each sequence's learned initial state, (N,).
        labels: Primitive labels, (N, T) per time step or (N,) per sequence.
        layers: Layers whose activations form the features (default V_S and P_S).
        balance_layers: See the module docstring.

    Returns:
        :class:`Reference` with N*T rows.
    """
    layers = tuple(layers)
    unknown = [k for k in layers if k not in LAYERS]
    if unknown:
        raise ValueError(f"unknown layers {unknown}; expected some of {LAYERS}")
    index = torch.as_tensor(train_index, dtype=torch.long, device=train_vision.device)
    steps = train_vision.shape[1]
    with torch.no_grad():
        u0 = network.learned_initial_internal(index)
        r = network.rollout(u0, steps, "closed", train_vision[:, :1], train_motor[:, :1], record=layers)
    return Reference.from_activations(r.activations, labels, layers, balance_layers)


def nearest_labels(reference: Reference, activations: dict[str, Tensor], chunk: int = 4096) -> Tensor:
    """Label of the nearest reference row (standardised Euclidean distance) for every query step.

    Args:
        reference: From :func:`build_reference`.
        activations: Query activations, layer -> (B, T, *shape) (e.g. ``ERSResult.activations``).
        chunk: Query rows per :func:`torch.cdist` call (bounds memory).

    Returns:
        Labels, (B, T) long.
    """
    query = reference.transform(activations)  # (B, T, F)
    b, t = query.shape[:2]
    rows = query.reshape(b * t, -1)
    nearest = torch.cat(
        [torch.cdist(rows[i : i + chunk], reference.features).argmin(1) for i in range(0, rows.shape[0], chunk)]
    )
    return reference.labels[nearest].view(b, t)


def _segment_starts(true: Tensor) -> Tensor:
    """(B, T) labels -> (B, T) bool, true at the first step of every segment (run of one label)."""
    starts = torch.ones_like(true, dtype=torch.bool)
    starts[:, 1:] = true[:, 1:] != true[:, :-1]
    return starts


def segment_index(true: Tensor) -> Tensor:
    """(B, T) labels -> (B, T) index of the segment (run of one label) each step belongs to: 0, 1, ..."""
    return _segment_starts(true).long().cumsum(1) - 1


def segment_offsets(true: Tensor) -> Tensor:
    """(B, T) labels -> (B, T) steps since the start of each step's segment (0 at its first step)."""
    b, t = true.shape
    time = torch.arange(t, device=true.device).expand(b, t)
    segment_start = torch.where(_segment_starts(true), time, torch.zeros_like(time)).cummax(dim=1).values
    return time - segment_start


def scored_mask(true: Tensor, skip: int) -> Tensor:
    """Steps at least ``skip`` steps after the start of their true segment, (B, T) bool.

    A segment is a maximal run of the same label in a row of ``true`` (B, T); its first step
    has offset 0, so ``skip=W`` leaves out the first W steps of every segment.
    """
    true = torch.as_tensor(true)
    if true.dim() == 1:
        true = true.unsqueeze(0)
    if skip < 0:
        raise ValueError(f"skip must be >= 0, got {skip}")
    return segment_offsets(true) >= skip


def segment_accuracy(pred: Tensor, true: Tensor, skip: int = 0) -> float:
    """Fraction of correctly labelled steps, scoring only steps >= ``skip`` into each segment.

    Args:
        pred: Predicted labels, (B, T).
        true: True labels, (B, T); segments are runs of the same label.
        skip: Steps to leave out at the start of each segment (e.g. the ERS window W, while the
            window still straddles the previous primitive).

    Returns:
        The accuracy, or NaN if no step is scored.
    """
    pred, true = torch.as_tensor(pred), torch.as_tensor(true)
    if pred.shape != true.shape:
        raise ValueError(f"pred and true differ in shape: {tuple(pred.shape)} vs {tuple(true.shape)}")
    mask = scored_mask(true, skip).view(true.shape)
    if not mask.any():
        return math.nan
    return (pred == true)[mask].float().mean().item()


def gesture_accuracy(pred: Tensor, true: Tensor, gesture_of: Sequence[int] | Tensor, skip: int = 0) -> float:
    """Accuracy at the level of gesture types: primitive labels mapped through ``gesture_of``.

    Segments (and so the skipped steps) are those of the true *primitive* labels.

    Args:
        pred: Predicted primitive labels, (B, T).
        true: True primitive labels, (B, T).
        gesture_of: Gesture type of each primitive label, indexable by label.
        skip: As in :func:`segment_accuracy`.
    """
    pred, true = torch.as_tensor(pred), torch.as_tensor(true)
    lookup = torch.as_tensor(gesture_of, dtype=torch.long, device=true.device)
    mask = scored_mask(true, skip).view(true.shape)
    if not mask.any():
        return math.nan
    return (lookup[pred] == lookup[true])[mask].float().mean().item()

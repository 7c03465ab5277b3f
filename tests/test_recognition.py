"""Tests of nearest-neighbour intention recognition and the segment-wise accuracies."""

from __future__ import annotations

import math

import pytest
import torch

from pvmdnn.config import ProprioceptivePathwayConfig, VisualPathwayConfig
from pvmdnn.network import PVMDNN
from pvmdnn.recognition import (
    Reference,
    build_reference,
    gesture_accuracy,
    nearest_labels,
    scored_mask,
    segment_accuracy,
)

torch.set_num_threads(1)


def synthetic(n_per_label: int, noise_features: int, generator: torch.Generator):
    """PS (4 features) carries the label (two clusters at ±1); VS is pure large-scale noise."""
    labels = torch.arange(2).repeat_interleave(n_per_label)  # (N,)
    centers = torch.tensor([[1.0, -1.0, 1.0, -1.0], [-1.0, 1.0, -1.0, 1.0]])
    ps = centers[labels].unsqueeze(1) + 0.1 * torch.randn(len(labels), 1, 4, generator=generator)  # (N, 1, 4)
    vs = 100.0 * torch.randn(len(labels), 1, noise_features, 1, 1, generator=generator)  # (N, 1, C, 1, 1)
    return {"VS": vs, "PS": ps}, labels


def test_nearest_labels_on_synthetic_clusters():
    g = torch.Generator().manual_seed(0)
    acts, labels = synthetic(20, 200, g)
    ref = Reference.from_activations(acts, labels, ("VS", "PS"))
    assert ref.features.shape == (40, 204) and ref.labels.shape == (40,)
    assert ref.layer_sizes == (200, 4)
    queries, true = synthetic(10, 200, g)
    # (B, T) = (20, 1) queries; the label lives in P_S only, V_S is noise 1000x larger.
    pred = nearest_labels(ref, queries)
    assert pred.shape == (20, 1)
    assert (pred[:, 0] == true).float().mean() == 1.0
    # Without balancing the layers, the 200 z-scored V_S noise features swamp the 4 of P_S.
    unbalanced = Reference.from_activations(acts, labels, ("VS", "PS"), balance_layers=False)
    assert (nearest_labels(unbalanced, queries)[:, 0] == true).float().mean() < 0.9


def test_reference_labels_per_step_and_chunks():
    g = torch.Generator().manual_seed(1)
    acts = {"PS": torch.randn(2, 5, 3, generator=g)}
    labels = torch.tensor([[0, 0, 1, 1, 1], [2, 2, 2, 0, 0]])
    ref = Reference.from_activations(acts, labels, ("PS",))
    # Each reference row is its own nearest neighbour, also when the queries are chunked.
    assert torch.equal(nearest_labels(ref, acts, chunk=3), labels)
    with pytest.raises(ValueError, match="labels"):
        Reference.from_activations(acts, torch.zeros(3, dtype=torch.long), ("PS",))
    with pytest.raises(KeyError, match="VS"):
        nearest_labels(ref, {"VS": acts["PS"]})


def test_build_reference_recovers_training_labels():
    torch.manual_seed(0)
    visual = VisualPathwayConfig(channels=(2, 3, 4), kernels=(3, 3, 3), strides=(1, 2, 2))
    net = PVMDNN((12, 16), 2, 10, 4, visual, ProprioceptivePathwayConfig(units=(6, 5, 4)))
    with torch.no_grad():
        for p in net.initial_states.values():
            p.normal_(0.0, 1.0)  # distinct "intentions" without training
    vision = torch.zeros(4, 6, 12, 16)
    motor = torch.full((4, 6, 2, 10), 0.1)
    ref = build_reference(net, vision, motor, torch.arange(4), labels=[3, 1, 2, 0])
    assert ref.features.shape[0] == 4 * 6 and ref.layers == ("VS", "PS")
    with torch.no_grad():
        u0 = net.learned_initial_internal(torch.arange(4))
        r = net.rollout(u0, 6, "closed", vision, motor, record=("VS", "PS"))
    pred = nearest_labels(ref, r.activations)
    assert torch.equal(pred, torch.tensor([3, 1, 2, 0]).view(4, 1).expand(4, 6))


def test_segment_accuracy_skips_segment_starts():
    true = torch.tensor([[0, 0, 0, 1, 1, 1, 1, 2, 2]])
    pred = torch.tensor([[0, 5, 0, 5, 5, 1, 0, 2, 5]])
    # skip=0: every step; correct at 0, 2, 5, 7.
    assert segment_accuracy(pred, true, skip=0) == pytest.approx(4 / 9)
    # skip=2: only offsets >= 2 in their segment: steps 2 (seg 0), 5 and 6 (seg 1); seg 2 is too short.
    assert scored_mask(true, 2).tolist() == [[False, False, True, False, False, True, True, False, False]]
    assert segment_accuracy(pred, true, skip=2) == pytest.approx(2 / 3)
    assert math.isnan(segment_accuracy(pred, true, skip=4))


def test_segments_restart_in_every_row():
    # Row 1 starts with the label row 0 ends with: its first step is still a segment start.
    true = torch.tensor([[0, 0, 1, 1], [1, 1, 1, 0]])
    assert scored_mask(true, 1).tolist() == [[False, True, False, True], [False, True, True, False]]
    pred = torch.tensor([[9, 0, 9, 1], [9, 9, 1, 9]])
    assert segment_accuracy(pred, true, skip=1) == pytest.approx(3 / 4)  # steps (0,1), (0,3), (1,2)


def test_gesture_accuracy_maps_primitives_to_gestures():
    gesture_of = [0, 0, 1, 1]  # primitives 0, 1 are gesture 0; 2, 3 gesture 1
    true = torch.tensor([[0, 0, 0, 2, 2, 2]])
    pred = torch.tensor([[1, 1, 2, 3, 3, 0]])
    assert segment_accuracy(pred, true) == 0.0
    assert gesture_accuracy(pred, true, gesture_of) == pytest.approx(4 / 6)
    # skip=1 scores steps 1, 2, 4, 5; gestures right at 1 and 4.
    assert gesture_accuracy(pred, true, gesture_of, skip=1) == pytest.approx(2 / 4)

"""PVMDNNModule's training aids: neutral-intention dropout and the teacher-forcing schedule."""

from __future__ import annotations

import pytest
import torch
from conftest import TINY_IMAGE, TINY_PROPRIO, TINY_VISUAL, smooth_sequences

from pvmdnn.lightning_module import PVMDNNModule
from pvmdnn.network import LAYERS, PROPRIO_LAYERS, VISUAL_LAYERS


def make_module(**kwargs) -> PVMDNNModule:
    torch.manual_seed(0)
    module = PVMDNNModule(TINY_IMAGE, 2, 10, 4, visual=TINY_VISUAL, proprio=TINY_PROPRIO, **kwargs)
    with torch.no_grad():
        for p in module.network.initial_states.values():
            p.normal_(0, 1.0)
    return module


def test_intention_dropout_neutralises_one_pathway_per_dropped_sequence():
    module = make_module()
    u0 = module.network.learned_initial_internal(torch.arange(4).repeat(50))  # 200 sequences
    torch.manual_seed(1)
    out = PVMDNNModule.drop_intentions(u0, 0.5)
    zero = {k: (out[k].flatten(1) == 0).all(1) for k in LAYERS}
    kept = {k: torch.equal(out[k][~zero[k]], u0[k][~zero[k]]) for k in LAYERS}
    assert all(kept.values())  # what is not dropped is the learned state itself
    p_dropped, v_dropped = zero["PS"], zero["VS"]
    for k in PROPRIO_LAYERS:
        assert torch.equal(zero[k], p_dropped)
    for k in VISUAL_LAYERS:
        assert torch.equal(zero[k], v_dropped)
    assert not (p_dropped & v_dropped).any()  # never both pathways
    assert 30 < p_dropped.sum() < 70 and 30 < v_dropped.sum() < 70  # about p/2 = 25% each of 200
    assert PVMDNNModule.drop_intentions(u0, 0.0)["VS"].equal(u0["VS"])


def test_intention_dropout_changes_the_training_loss_only():
    vision, motor, joints = smooth_sequences(4, 6, TINY_IMAGE)
    batch = {
        "vision": torch.from_numpy(vision),
        "motor": torch.from_numpy(motor).float(),
        "idxd": torch.arange(4),
    }
    plain, dropped = make_module(), make_module(intention_dropout=1.0)
    _, e_v0, e_p0 = plain.losses(batch)
    torch.manual_seed(0)
    _, e_v1, e_p1 = dropped.losses(batch, intention_dropout=1.0)
    assert not torch.allclose(e_v0 + e_p0, e_v1 + e_p1)
    _, e_v2, e_p2 = dropped.losses(batch)  # validation / generation: the learned states
    torch.testing.assert_close(e_v2, e_v0)
    torch.testing.assert_close(e_p2, e_p0)


@pytest.mark.parametrize(("key", "value"), [("intention_dropout", 1.2), ("teacher_forcing", -0.1)])
def test_training_aid_values_are_checked(key, value):
    with pytest.raises(ValueError, match=f"model.{key} must be in"):
        make_module(**{key: value})

"""pvmdnn.evaluation.coupling_scores: generation with one pathway's intention taken away."""

from __future__ import annotations

import torch
from conftest import TINY_IMAGE, smooth_sequences, tiny_network

from pvmdnn.codec import SoftmaxCodec
from pvmdnn.evaluation import coupling_scores, generation_scores


def batch_of(n: int = 3, length: int = 8) -> dict[str, torch.Tensor]:
    vision, motor, joints = smooth_sequences(n, length, TINY_IMAGE)
    return {
        "vision": torch.from_numpy(vision).double(),
        "motor": torch.from_numpy(motor).double(),
        "joints": torch.from_numpy(joints).double(),
        "idxd": torch.arange(n),
    }


def test_a_neutral_pathway_only_hears_the_other_through_the_lateral_kernels():
    net, codec, batch = tiny_network().double(), SoftmaxCodec(), batch_of()
    base = coupling_scores(net, codec, batch)
    gen, _ = generation_scores(net, codec, batch)
    assert base["vision_mse_visual_neutral"] != gen["vision_mse"]  # the visual intention was removed
    assert base["joint_rmse_deg_proprio_neutral"] != gen["joint_rmse_deg"]
    with torch.no_grad():  # other proprioceptive intentions: the neutral visual pathway hears them via P_S -> V_S
        for k in ("PF", "PM", "PS"):
            net.initial_states[k].mul_(-1.5)
    moved = coupling_scores(net, codec, batch)
    assert moved["vision_mse_visual_neutral"] != base["vision_mse_visual_neutral"]
    with torch.no_grad():  # ...and not at all once the P_S -> V_S kernel is zero
        net.k_p2v.zero_()
        cut = coupling_scores(net, codec, batch)["vision_mse_visual_neutral"]
        for k in ("PF", "PM", "PS"):
            net.initial_states[k].mul_(-1.0)
        assert coupling_scores(net, codec, batch)["vision_mse_visual_neutral"] == cut


def test_a_pathway_reset_mid_sequence_is_scored_from_the_reset_on():
    net, codec, batch = tiny_network().double(), SoftmaxCodec(), batch_of(length=9)
    scores = coupling_scores(net, codec, batch, reset_step=3)
    assert scores["reset_step"] == 3
    gen, _ = generation_scores(net, codec, batch)
    assert scores["vision_mse_from_reset"] != gen["vision_mse"]  # scored on steps 3.. only
    assert scores["vision_mse_visual_reset"] != scores["vision_mse_from_reset"]
    assert scores["joint_rmse_deg_proprio_reset"] != scores["joint_rmse_deg_from_reset"]
    with torch.no_grad():  # a reset layer is neutral: its old state no longer matters once V_S is cut off
        net.k_p2v.zero_()
        net.k_v2p.zero_()
        cut = coupling_scores(net, codec, batch, reset_step=3)
        for k in ("VF", "VM", "VS"):
            net.initial_states[k].mul_(-1.0)
        moved = coupling_scores(net, codec, batch, reset_step=3)
    assert moved["joint_rmse_deg_proprio_reset"] == cut["joint_rmse_deg_proprio_reset"]  # P never hears V
    assert moved["vision_mse_from_reset"] != cut["vision_mse_from_reset"]

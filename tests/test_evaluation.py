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

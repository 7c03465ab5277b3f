"""The release's dynamics (pvmdnn.dynamics, ``dynamics="release"``) against a numpy step written from its source."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import TINY_IMAGE, TINY_PROPRIO, TINY_VISUAL, smooth_sequences, tiny_network
from test_network import act, numpy_of, numpy_step

from pvmdnn.dynamics import DYNAMICS
from pvmdnn.lightning_module import PVMDNNModule
from pvmdnn.network import LAYERS, PVMDNN


def release_network() -> PVMDNN:
    net = tiny_network()  # the reference implementation, with non-zero biases and initial states
    net.dynamics, net.lateral_timing = DYNAMICS["release"], "previous"
    return net


@pytest.mark.parametrize("mode", ["open", "closed"])
def test_release_rollout_matches_the_releases_step(mode):
    net = release_network()
    vision, motor, _ = smooth_sequences(3, 5, TINY_IMAGE)
    h = net.learned_initial_internal(torch.arange(3))
    r = net.rollout(h, 4, mode, torch.from_numpy(vision), torch.from_numpy(motor), record="all")
    for b in range(3):
        # the release's initial tuple (1.7159 tanh(2h/3), h): the first field is what the leak and the
        # neighbours read, the second what the recurrent kernel reads; later steps hold (u, y)
        hb = {k: numpy_of(x[b]).astype(np.float64) for k, x in h.items()}
        u, v = {k: act(x) for k, x in hb.items()}, hb
        v_in, m_in = vision[b, 0], motor[b, 0]
        for t in range(4):
            u, v, v_out, p_out = numpy_step(net, u, v, v_in, m_in, release=u)
            for k in LAYERS:
                np.testing.assert_allclose(numpy_of(r.internal[k][b, t]), u[k], atol=1e-5)
                np.testing.assert_allclose(numpy_of(r.activations[k][b, t]), v[k], atol=1e-5)
            np.testing.assert_allclose(numpy_of(r.vision[b, t]), v_out, atol=1e-5)
            np.testing.assert_allclose(numpy_of(r.motor[b, t]), p_out, atol=1e-5)
            v_in, m_in = (v_out, p_out) if mode == "closed" else (vision[b, t + 1], motor[b, t + 1])


def test_release_differs_from_the_paper_and_can_leave_the_tanh_range():
    paper, release = tiny_network(), release_network()
    vision, motor, _ = smooth_sequences(3, 5, TINY_IMAGE)
    h = paper.learned_initial_internal(torch.arange(3))
    args = (4, "open", torch.from_numpy(vision), torch.from_numpy(motor))
    a, b = paper.rollout(h, *args), release.rollout(h, *args)
    assert (a.vision - b.vision).abs().max() > 1e-3
    with torch.no_grad():
        release.visual.b_out.fill_(3.0)  # V_O = 1.7159 tanh(2u/3) reaches past 1
    assert release.rollout(h, *args).vision.max() > 1.0


def test_release_needs_the_reference_implementation():
    with pytest.raises(ValueError, match="dynamics 'release' runs on impl 'reference' only"):
        PVMDNN(TINY_IMAGE, 2, 10, 3, TINY_VISUAL, TINY_PROPRIO, impl="fast", dynamics="release")
    with pytest.raises(ValueError, match=r"dynamics must be one of \['paper', 'release'\], got 'tf'"):
        PVMDNN(TINY_IMAGE, 2, 10, 3, TINY_VISUAL, TINY_PROPRIO, impl="reference", dynamics="tf")
    net = PVMDNN(TINY_IMAGE, 2, 10, 3, TINY_VISUAL, TINY_PROPRIO, impl="reference", dynamics="release")
    assert net.lateral_timing == "previous"  # the release reads V_S at t-1 whatever lateral_timing says
    net.impl = "fast"
    vision, motor, _ = smooth_sequences(3, 3, TINY_IMAGE)
    with pytest.raises(ValueError, match="set model.init_args.impl: reference"):
        net.imagine(
            net.learned_initial_internal(torch.arange(3)),
            torch.from_numpy(vision[:, 0]),
            torch.from_numpy(motor[:, 0]),
            2,
        )
    with pytest.raises(ValueError, match="model.dynamics must be one of"):
        PVMDNNModule(image_size=TINY_IMAGE, num_sequences=3, dynamics="TF")
    with pytest.raises(ValueError, match="runs on model.impl 'reference' only, got impl 'fast'"):
        PVMDNNModule(image_size=TINY_IMAGE, num_sequences=3, dynamics="release")

"""The authors' conventions as options: ``lateral_timing`` and ``loss_reduction``, against numpy."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import tiny_network
from test_fast import assert_close, make_inputs, make_net, run

import pvmdnn.fast as fast
from pvmdnn.lightning_module import PVMDNNModule
from pvmdnn.network import LAYERS, MODES, PVMDNN, State


def _np(x: torch.Tensor) -> np.ndarray:
    return x.detach().double().numpy()


def numpy_ps_drive(net: PVMDNN, prev: State, now_vs: torch.Tensor, timing: str) -> np.ndarray:
    """u_PS^t of Eq. (3) in numpy from the states at t-1 and V_S at t, with the lateral read at t or t-1."""
    pro = net.proprio
    tau = pro.tau["PS"]
    y_ps, y_pm = _np(prev.v["PS"]), _np(prev.v["PM"])
    v_s = _np(prev.v["VS"] if timing == "previous" else now_vs)  # (B, C, H, W)
    k = _np(net.k_v2p)  # (N_S, C, H, W): a valid convolution over all of V_S is a full contraction
    lateral = np.einsum("bchw,nchw->bn", v_s, k)
    drive = y_ps @ _np(pro.w_ss).T + y_pm @ _np(pro.w_ms).T + lateral + _np(pro.b_s)
    return (1 - 1 / tau) * _np(prev.u["PS"]) + drive / tau


@pytest.mark.parametrize("impl", ["reference", "fast"])
@pytest.mark.parametrize("timing", ["paper", "previous"])
def test_lateral_timing_matches_numpy(impl, timing):
    """P_S^t reads V_S^t (the paper) or V_S^{t-1} (the release); V_S^t reads P_S^{t-1} either way."""
    net = tiny_network().double()
    net.impl, net.lateral_timing = impl, timing
    vision, motor, init = make_inputs(net, batch=2, steps=4)
    with torch.no_grad():
        r = net.rollout(init, 4, "open", vision, motor, record="all")
    for t in (1, 2, 3):
        prev = State({k: r.internal[k][:, t - 1] for k in LAYERS}, {k: r.activations[k][:, t - 1] for k in LAYERS})
        want = numpy_ps_drive(net, prev, r.activations["VS"][:, t], timing)
        np.testing.assert_allclose(_np(r.internal["PS"][:, t]), want, rtol=1e-10, atol=1e-12)
        other = numpy_ps_drive(net, prev, r.activations["VS"][:, t], "paper" if timing == "previous" else "previous")
        assert np.abs(other - want).max() > 1e-3  # the two timings do differ


@pytest.mark.parametrize("kind", ["tiny", "strided"])
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("layout", ["nchw", "channels_last"])
def test_fast_matches_reference_with_previous_lateral(kind, mode, layout, monkeypatch):
    """Outputs and every gradient (weights, inputs, initial states) of the two implementations agree."""
    monkeypatch.setattr(fast, "CHANNELS_LAST_MIN_BATCH", 1 if layout == "channels_last" else 10**9)
    net = make_net(kind)
    net.lateral_timing = "previous"
    vision, motor, init = make_inputs(net, batch=2, steps=6)
    ref = run(net, "reference", mode, 6, vision, motor, init, teacher=0.3 if mode == "closed" else 0.0)
    got = run(net, "fast", mode, 6, vision, motor, init, teacher=0.3 if mode == "closed" else 0.0)
    assert_close(ref[0], got[0], 1e-10, 1e-12, f"{kind}/{mode} output")
    assert_close(ref[1], got[1], 1e-10, 1e-12, f"{kind}/{mode} grad")
    net.lateral_timing = "paper"
    paper = run(net, "fast", mode, 6, vision, motor, init)
    assert (paper[0]["motor"] - got[0]["motor"]).abs().max() > 1e-6


def test_lateral_timing_is_checked():
    with pytest.raises(ValueError, match="lateral_timing"):
        PVMDNN(lateral_timing="t-1")
    with pytest.raises(ValueError, match="model.lateral_timing"):
        PVMDNNModule(lateral_timing="release")


def _module(reduction: str) -> PVMDNNModule:
    from conftest import TINY_IMAGE, TINY_PROPRIO, TINY_VISUAL

    torch.manual_seed(0)
    m = PVMDNNModule(TINY_IMAGE, 2, 10, 3, None, TINY_VISUAL, TINY_PROPRIO, impl="reference", loss_reduction=reduction)
    return m.double()


@pytest.mark.parametrize("reduction", ["sum", "mean"])
def test_loss_reduction_matches_numpy(reduction):
    """``sum``: Eq. (6)-(7) per sequence; ``mean``: the release's reduce_mean (per pixel and step; per step)."""
    module = _module(reduction)
    g = np.random.default_rng(0)
    b, length, (h, w) = 3, 7, module.network.image_size
    vision = torch.from_numpy(g.uniform(-1, 1, (b, length, h, w)))
    motor = torch.softmax(torch.from_numpy(g.normal(size=(b, length, 2, 10))), -1)
    batch = {"vision": vision, "motor": motor, "idxd": torch.arange(b)}
    rollout, e_v, e_p = module.losses(batch)
    pred_v, pred_m = _np(rollout.vision), _np(rollout.motor)
    tv, tm = vision[:, 1:].numpy(), motor[:, 1:].numpy()
    sq = (tv - pred_v) ** 2  # (B, T, H, W)
    kl = (tm * (np.log(tm) - np.log(pred_m))).sum((2, 3))  # (B, T)
    if reduction == "sum":
        want_v, want_p = sq.sum((1, 2, 3)).mean(), kl.sum(1).mean()
    else:
        want_v, want_p = sq.mean(), kl.mean()  # over (B, T, H, W) and (B, T), as tf.reduce_mean
    np.testing.assert_allclose(float(e_v.detach()), want_v, rtol=1e-10)
    np.testing.assert_allclose(float(e_p.detach()), want_p, rtol=1e-10)


def test_loss_reduction_mean_is_sum_with_motor_weight_hw():
    """Under Adam the two differ by a constant factor only: mean = (E_V + H·W·E_P) / (T·H·W)."""
    g = np.random.default_rng(1)
    mean, total = _module("mean"), _module("sum")
    h, w = mean.network.image_size
    vision = torch.from_numpy(g.uniform(-1, 1, (2, 6, h, w)))
    motor = torch.softmax(torch.from_numpy(g.normal(size=(2, 6, 2, 10))), -1)
    batch = {"vision": vision, "motor": motor, "idxd": torch.arange(2)}
    _, mv, mp = mean.losses(batch)
    _, sv, sp = total.losses(batch)
    np.testing.assert_allclose(float((mv + mp).detach()), float((sv + h * w * sp).detach()) / (5 * h * w), rtol=1e-10)


def test_loss_reduction_is_checked():
    with pytest.raises(ValueError, match="model.loss_reduction"):
        _module("average")

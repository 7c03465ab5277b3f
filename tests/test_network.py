"""The network against a direct (numpy, loop-based) computation of Eq. (1)-(4), shapes and modes."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import TEST_DEVICE, TINY_IMAGE, smooth_sequences, tiny_network

from pvmdnn.config import ProprioceptivePathwayConfig, VisualPathwayConfig
from pvmdnn.network import LAYERS, PVMDNN, State, prediction_errors


# ---------------------------------------------------------------- a direct numpy implementation
def conv_valid(x, k, s):
    """out[o, i, j] = Σ_c Σ_a Σ_b k[o, c, a, b] x[c, i s + a, j s + b]."""
    c_out, c_in, kh, kw = k.shape
    h = (x.shape[1] - kh) // s + 1
    w = (x.shape[2] - kw) // s + 1
    out = np.zeros((c_out, h, w))
    for i in range(h):
        for j in range(w):
            patch = x[:, i * s : i * s + kh, j * s : j * s + kw]
            out[:, i, j] = np.tensordot(k, patch, axes=([1, 2, 3], [0, 1, 2]))
    return out


def conv_transposed(x, k, s, out_hw):
    """out[o, i s + a, j s + b] += k[c, o, a, b] x[c, i, j] (rows/cols past the kernel reach stay 0)."""
    c_in, c_out, kh, kw = k.shape
    out = np.zeros((c_out, *out_hw))
    for i in range(x.shape[1]):
        for j in range(x.shape[2]):
            out[:, i * s : i * s + kh, j * s : j * s + kw] += np.tensordot(x[:, i, j], k, axes=(0, 0))
    return out


def conv_same(x, k):
    r = k.shape[-1]
    xp = np.pad(x, ((0, 0), ((r - 1) // 2, r // 2), ((r - 1) // 2, r // 2)))
    return conv_valid(xp, k, 1)


def act(u):
    return 1.7159 * np.tanh(2.0 / 3.0 * u)


def numpy_step(net: PVMDNN, u: dict, v: dict, vision_in: np.ndarray, motor_in: np.ndarray, release: dict | None = None):
    """Eq. (1)-(4) for one sequence, written term by term from the paper.

    ``release`` (the authors' release, read from its ``pvmdnn_model.py``): the layers pass that (their u at
    t-1) to each other instead of v, P_S reads V_S at t-1, and V_O = 1.7159 tanh(2u_O/3).
    """
    P = {n: p.detach().cpu().double().numpy() for n, p in net.named_parameters()}
    q = v if release is None else release  # what the layers pass to each other
    vis, pro = net.visual, net.proprio
    s0, s1, s2 = vis.strides
    tf, tm, ts = (vis.tau[k] for k in ("VF", "VM", "VS"))
    sizes = vis.map_sizes
    # V_S: recurrent V_S(t-1), bottom-up V_M(t-1), lateral P_S(t-1), bias.
    lat_v = np.tensordot(q["PS"], P["k_p2v"], axes=(0, 0))
    d_s = conv_same(v["VS"], P["visual.k_rec_s"]) + conv_valid(q["VM"], P["visual.k_ms"], s2) + lat_v
    d_s += P["visual.b_s"][:, None, None]
    # V_M: recurrent, bottom-up V_F(t-1), top-down V_S(t-1).
    d_m = conv_same(v["VM"], P["visual.k_rec_m"]) + conv_valid(q["VF"], P["visual.k_fm"], s1)
    d_m += conv_transposed(q["VS"], P["visual.k_sm"], s2, sizes["VM"]) + P["visual.b_m"][:, None, None]
    # V_F: recurrent, top-down V_M(t-1), input V^t.
    d_f = conv_same(v["VF"], P["visual.k_rec_f"]) + conv_transposed(q["VM"], P["visual.k_mf"], s1, sizes["VF"])
    d_f += conv_valid(vision_in[None], P["visual.k_in"], s0) + P["visual.b_f"][:, None, None]
    un = {
        "VF": (1 - 1 / tf) * u["VF"] + d_f / tf,
        "VM": (1 - 1 / tm) * u["VM"] + d_m / tm,
        "VS": (1 - 1 / ts) * u["VS"] + d_s / ts,
    }
    vn = {k: act(x) for k, x in un.items()}
    out_act = np.tanh if release is None else act
    v_out = out_act(conv_transposed(vn["VF"], P["visual.k_out"], s0, sizes["VI"])[0] + P["visual.b_out"][0])
    # Proprioception: P_S reads V_S at time t (the release: V_S passed at t-1).
    lat_p = np.tensordot(P["k_v2p"], vn["VS"] if release is None else q["VS"], axes=([1, 2, 3], [0, 1, 2]))
    pf, pm, ps = (pro.tau[k] for k in ("PF", "PM", "PS"))
    d_pf = P["proprio.w_ff"] @ v["PF"] + P["proprio.w_mf"] @ q["PM"] + P["proprio.w_in"] @ motor_in.ravel()
    d_pm = P["proprio.w_mm"] @ v["PM"] + P["proprio.w_fm"] @ q["PF"] + P["proprio.w_sm"] @ q["PS"]
    d_ps = P["proprio.w_ss"] @ v["PS"] + P["proprio.w_ms"] @ q["PM"] + lat_p
    un["PF"] = (1 - 1 / pf) * u["PF"] + (d_pf + P["proprio.b_f"]) / pf
    un["PM"] = (1 - 1 / pm) * u["PM"] + (d_pm + P["proprio.b_m"]) / pm
    un["PS"] = (1 - 1 / ps) * u["PS"] + (d_ps + P["proprio.b_s"]) / ps
    for k in ("PF", "PM", "PS"):
        vn[k] = act(un[k])
    logits = (P["proprio.w_out"] @ vn["PF"] + P["proprio.b_out"]).reshape(pro.num_joints, pro.softmax_units)
    e = np.exp(logits - logits.max(-1, keepdims=True))
    return un, vn, v_out, e / e.sum(-1, keepdims=True)


@pytest.fixture
def device_net() -> PVMDNN:
    """The tiny network on ``TEST_DEVICE`` (tests marked ``device``)."""
    return tiny_network().to(TEST_DEVICE)


def on_device(*arrays: np.ndarray) -> list[torch.Tensor]:
    return [torch.from_numpy(a).to(TEST_DEVICE) for a in arrays]


def numpy_of(x: torch.Tensor) -> np.ndarray:
    return x.detach().cpu().numpy()


@pytest.mark.device
def test_step_matches_direct_computation_of_eq_1_to_4(device_net):
    vision, motor, _ = smooth_sequences(3, 4, TINY_IMAGE)
    idx = torch.arange(3, device=TEST_DEVICE)
    u0 = device_net.learned_initial_internal(idx)
    rollout = device_net.rollout(u0, 3, "open", *on_device(vision, motor), record="all")
    for b in range(3):
        u = {k: numpy_of(x[b]).astype(np.float64) for k, x in u0.items()}
        v = {k: np.tanh(x) for k, x in u.items()}  # initial activations: tanh(u^0)
        for t in range(3):
            u, v, v_out, p_out = numpy_step(device_net, u, v, vision[b, t], motor[b, t])
            for k in LAYERS:
                np.testing.assert_allclose(numpy_of(rollout.internal[k][b, t]), u[k], atol=1e-5)
                np.testing.assert_allclose(numpy_of(rollout.activations[k][b, t]), v[k], atol=1e-5)
            np.testing.assert_allclose(numpy_of(rollout.vision[b, t]), v_out, atol=1e-5)
            np.testing.assert_allclose(numpy_of(rollout.motor[b, t]), p_out, atol=1e-5)


def test_leaky_integration_of_a_layer_without_drive():
    """With all kernels and biases zero, u^t = (1 - 1/τ)^t u^0 in every context layer."""
    net = tiny_network()
    with torch.no_grad():
        for p in net.weights():
            p.zero_()
    u0 = net.learned_initial_internal(torch.arange(2))
    vision, motor, _ = smooth_sequences(2, 3, TINY_IMAGE)
    r = net.rollout(u0, 3, "open", torch.from_numpy(vision), torch.from_numpy(motor), record="all")
    for k in LAYERS:
        tau = {**net.visual.tau, **net.proprio.tau}[k]
        for t in range(3):
            torch.testing.assert_close(r.internal[k][:, t], u0[k] * (1 - 1 / tau) ** (t + 1))
    torch.testing.assert_close(r.vision, torch.zeros_like(r.vision))  # tanh(0)
    torch.testing.assert_close(r.motor, torch.full_like(r.motor, 0.1))  # uniform softmax


def test_table1_shapes_and_initial_state_count():
    net = PVMDNN()
    assert net.visual.map_sizes == {"VI": (48, 64), "VF": (44, 60), "VM": (21, 29), "VS": (9, 13)}
    expected = {"VF": (4, 44, 60), "VM": (8, 21, 29), "VS": (12, 9, 13), "PF": (30,), "PM": (20,), "PS": (10,)}
    assert {k: net.layer_shape(k) for k in LAYERS} == expected
    per_sequence = sum(p[0].numel() for p in net.initial_states.values())
    assert per_sequence == 16_896
    assert net.initial_states["VF"].shape[0] == 16
    assert all(float(p.detach().abs().max()) == 0.0 for p in net.initial_states.values())  # neutral start
    assert tuple(net.k_p2v.shape) == (10, 12, 9, 13) and tuple(net.k_v2p.shape) == (10, 12, 9, 13)
    assert tuple(net.proprio.w_in.shape) == (30, 20) and tuple(net.proprio.w_out.shape) == (20, 30)
    r = net.imagine(net.neutral_initial_internal(2), torch.zeros(2, 48, 64), torch.full((2, 2, 10), 0.1), 2)
    assert r.vision.shape == (2, 2, 48, 64) and r.motor.shape == (2, 2, 2, 10)
    torch.testing.assert_close(r.motor.sum(-1), torch.ones(2, 2, 2))


@pytest.mark.parametrize(
    ("mode", "vision_follows", "motor_follows"),
    [("closed", False, False), ("open", True, True), ("vision_external", True, False), ("motor_external", False, True)],
)
def test_modes_feed_back_or_take_external_inputs(tiny_net, mode, vision_follows, motor_follows):
    vision, motor, _ = smooth_sequences(2, 6, TINY_IMAGE)
    vision, motor = torch.from_numpy(vision), torch.from_numpy(motor)
    u0 = tiny_net.learned_initial_internal(torch.arange(2))
    base = tiny_net.rollout(u0, 5, mode, vision, motor)
    v2 = vision.clone()
    v2[:, 1:] = -v2[:, 1:]  # change the external vision after t = 0 only
    m2 = motor.clone()
    m2[:, 1:] = m2[:, 1:].flip(-1)
    by_vision = tiny_net.rollout(u0, 5, mode, v2, motor)
    by_motor = tiny_net.rollout(u0, 5, mode, vision, m2)
    assert (not torch.allclose(by_vision.vision, base.vision)) == vision_follows
    assert (not torch.allclose(by_motor.motor, base.motor)) == motor_follows
    torch.testing.assert_close(by_vision.vision[:, 0], base.vision[:, 0])  # step 0 is identical


@pytest.mark.device
def test_closed_loop_feeds_predictions_back(device_net):
    vision, motor = on_device(*smooth_sequences(2, 5, TINY_IMAGE)[:2])
    u0 = device_net.learned_initial_internal(torch.arange(2, device=TEST_DEVICE))
    closed = device_net.rollout(u0, 4, "closed", vision, motor)
    fed = torch.cat([vision[:, :1], closed.vision[:, :-1]], 1)
    fed_motor = torch.cat([motor[:, :1], closed.motor[:, :-1]], 1)
    opened = device_net.rollout(u0, 4, "open", fed, fed_motor)
    torch.testing.assert_close(opened.vision, closed.vision)
    torch.testing.assert_close(opened.motor, closed.motor)


@pytest.mark.device
def test_rollout_continues_from_final_state(device_net):
    vision, motor = on_device(*smooth_sequences(1, 6, TINY_IMAGE)[:2])
    u0 = device_net.learned_initial_internal(torch.arange(1, device=TEST_DEVICE))
    whole = device_net.rollout(u0, 6, "open", vision, motor)
    first = device_net.rollout(u0, 3, "open", vision, motor)
    second = device_net.rollout(first.final, 3, "open", vision[:, 3:], motor[:, 3:])
    torch.testing.assert_close(torch.cat([first.vision, second.vision], 1), whole.vision)
    assert isinstance(first.final, State)


@pytest.mark.device
def test_loss_matches_eq_6_and_7(device_net):
    vision, motor = on_device(*smooth_sequences(2, 5, TINY_IMAGE)[:2])
    r = device_net.rollout(
        device_net.learned_initial_internal(torch.arange(2, device=TEST_DEVICE)), 4, "closed", vision, motor
    )
    e_v, e_p = prediction_errors(r, vision[:, 1:], motor[:, 1:])
    v, vt = numpy_of(r.vision).astype(np.float64), numpy_of(vision[:, 1:]).astype(np.float64)
    y, yt = numpy_of(r.motor).astype(np.float64), numpy_of(motor[:, 1:]).astype(np.float64)
    for b in range(2):
        np.testing.assert_allclose(e_v[b].item(), ((vt[b] - v[b]) ** 2).sum(), rtol=1e-5)
        np.testing.assert_allclose(e_p[b].item(), (yt[b] * np.log(yt[b] / y[b])).sum(), rtol=1e-4)
    assert (e_p > 0).all()
    # A perfect prediction gives zero KL.
    r.motor_log = motor[:, 1:].log()
    assert prediction_errors(r, vision[:, 1:], motor[:, 1:])[1].abs().max() < 1e-6


def test_gradients_reach_each_sequence_initial_state_only_if_used(tiny_net):
    vision, motor, _ = smooth_sequences(2, 5, TINY_IMAGE)
    vision, motor = torch.from_numpy(vision), torch.from_numpy(motor)
    idx = torch.tensor([0, 2])  # sequence 1 is not in the batch
    r = tiny_net.rollout(tiny_net.learned_initial_internal(idx), 4, "closed", vision, motor)
    e_v, e_p = prediction_errors(r, vision[:, 1:], motor[:, 1:])
    (e_v + e_p).sum().backward()
    for k, p in tiny_net.initial_states.items():
        assert p.grad[0].abs().sum() > 0 and p.grad[2].abs().sum() > 0, k
        assert p.grad[1].abs().sum() == 0, k
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in tiny_net.weights())


def test_bad_sizes_and_modes_are_refused():
    with pytest.raises(ValueError, match="kernel does not fit"):
        PVMDNN((8, 8), visual=VisualPathwayConfig(kernels=(5, 4, 5)))
    with pytest.raises(ValueError, match="time constants"):
        VisualPathwayConfig(tau=(0.5, 4, 8))
    with pytest.raises(ValueError, match="proprio.units"):
        ProprioceptivePathwayConfig(units=(30, 0, 10))
    with pytest.raises(ValueError, match="impl"):
        PVMDNN(impl="gpu")
    net = tiny_network()
    v, m, _ = smooth_sequences(1, 3, TINY_IMAGE)
    with pytest.raises(ValueError, match="unknown rollout mode"):
        net.rollout(net.neutral_initial_internal(1), 2, "dream", torch.from_numpy(v), torch.from_numpy(m))
    with pytest.raises(ValueError, match="needs 5 external vision"):
        net.rollout(net.neutral_initial_internal(1), 5, "open", torch.from_numpy(v), torch.from_numpy(m))

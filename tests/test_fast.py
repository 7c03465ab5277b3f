"""The fast rollout (pvmdnn.fast) against the plain reference: outputs and gradients.

The tests marked ``device`` run on ``PVMDNN_TEST_DEVICE`` (default cpu; see tests/conftest.py)."""

from __future__ import annotations

import copy
import json

import pytest
import torch
from conftest import TEST_DEVICE, load_script

import pvmdnn.fast as fast
from pvmdnn.config import ProprioceptivePathwayConfig, VisualPathwayConfig
from pvmdnn.network import LAYERS, MODES, PVMDNN, State, context_activation, prediction_errors

CONFIGS = {
    # V_F 9x11 (odd: padded and masked blocks), V_M 4x5 (output_padding 1), s2 = 1
    "tiny": dict(
        image_size=(11, 13),
        visual=VisualPathwayConfig(channels=(2, 2, 3), kernels=(3, 2, 3), strides=(1, 2, 1)),
        proprio=ProprioceptivePathwayConfig(units=(5, 4, 3)),
    ),
    # even sizes: exact blocks
    "even": dict(
        image_size=(12, 16),
        visual=VisualPathwayConfig(channels=(2, 3, 4), kernels=(3, 4, 3)),
        proprio=ProprioceptivePathwayConfig(units=(5, 4, 3)),
    ),
    # strided input layer, 3x3 recurrent kernels, 5 softmax units
    "strided": dict(
        image_size=(15, 17),
        softmax_units=5,
        visual=VisualPathwayConfig(channels=(2, 3, 2), kernels=(3, 3, 2), strides=(2, 2, 1), recurrent_kernel=3),
        proprio=ProprioceptivePathwayConfig(units=(5, 4, 3)),
    ),
}


def make_net(kind: str, dtype=torch.float64, seed: int = 0) -> PVMDNN:
    torch.manual_seed(seed)
    net = PVMDNN(num_sequences=3, **CONFIGS[kind]) if kind != "table1" else PVMDNN(num_sequences=3)
    with torch.no_grad():  # non-zero biases so that every term is exercised
        for name, p in net.named_parameters():
            if ".b_" in name:
                p.normal_(0, 0.3)
    return net.to(dtype).to(TEST_DEVICE)


def make_inputs(net: PVMDNN, batch: int, steps: int, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    dtype = net.visual.k_in.dtype
    h, w = net.image_size
    vision = (torch.rand(batch, steps + 1, h, w, generator=g) * 2 - 1).to(dtype)
    motor = torch.softmax(torch.randn(batch, steps + 1, net.num_joints, net.softmax_units, generator=g), -1)
    init = {k: 0.5 * torch.randn(batch, *net.layer_shape(k), generator=g) for k in LAYERS}
    return (
        vision.to(TEST_DEVICE),
        motor.to(dtype).to(TEST_DEVICE),
        {k: x.to(TEST_DEVICE, dtype) for k, x in init.items()},
    )


def run(net: PVMDNN, impl: str, mode: str, steps: int, vision, motor, init, record=LAYERS, state_v=None, teacher=0.0):
    """Rollout + a loss touching every output; returns (outputs, gradients)."""
    net.impl = impl
    for p in net.parameters():
        p.grad = None
    vision = vision.clone().requires_grad_(True)
    motor = motor.clone().requires_grad_(True)
    u0 = {k: x.clone().requires_grad_(True) for k, x in init.items()}
    initial = u0 if state_v is None else State(u0, state_v(u0))
    r = net.rollout(initial, steps, mode, vision, motor, record, teacher_forcing=teacher)
    e_v, e_p = prediction_errors(
        r, torch.tanh(3 * vision.detach()[:, 1 : steps + 1]), torch.softmax(2 * motor.detach()[:, 1 : steps + 1], -1)
    )
    loss = (e_v + 0.7 * e_p).sum()
    for i, k in enumerate(record):
        loss = loss + 0.1 * (i + 1) * r.activations[k].sin().sum() + 0.01 * r.internal[k].pow(2).sum()
    for k in LAYERS:
        loss = loss + 0.05 * r.final.u[k].cos().sum() + 0.03 * r.final.v[k].sum()
    loss.backward()
    out = {"vision": r.vision, "motor": r.motor, "motor_log": r.motor_log}
    out.update({f"act_{k}": r.activations[k] for k in record})
    out.update({f"int_{k}": r.internal[k] for k in record})
    out.update({f"final_u_{k}": r.final.u[k] for k in LAYERS})
    out.update({f"final_v_{k}": r.final.v[k] for k in LAYERS})
    grads = {n: p.grad for n, p in net.named_parameters()}
    grads.update(vision=vision.grad, motor=motor.grad)
    grads.update({f"u0_{k}": u0[k].grad for k in LAYERS})
    return {k: v.detach() for k, v in out.items()}, grads


def assert_close(ref: dict, got: dict, rtol: float, atol: float, what: str) -> None:
    assert ref.keys() == got.keys()
    for k in ref:
        a, b = ref[k], got[k]
        if a is None or b is None:
            # a gradient the reference never produces (a parameter the mode does not use)
            assert a is None and (b is None or not b.any()), f"{what} {k}: {a is None} vs {b is None}"
            continue
        assert a.shape == b.shape, f"{what} {k}: shape {tuple(a.shape)} vs {tuple(b.shape)}"
        torch.testing.assert_close(b, a, rtol=rtol, atol=atol, msg=lambda m, k=k: f"{what} {k}: {m}")


@pytest.mark.device
@pytest.mark.parametrize("kind", sorted(CONFIGS))
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("layout", ["nchw", "channels_last"])
def test_fast_matches_reference_tiny(kind, mode, layout, monkeypatch):
    monkeypatch.setattr(fast, "CHANNELS_LAST_MIN_BATCH", 1 if layout == "channels_last" else 10**9)
    net = make_net(kind)
    vision, motor, init = make_inputs(net, batch=2, steps=6)
    ref = run(net, "reference", mode, 6, vision, motor, init)
    got = run(net, "fast", mode, 6, vision, motor, init)
    assert_close(ref[0], got[0], 1e-10, 1e-12, f"{kind}/{mode} output")
    assert_close(ref[1], got[1], 1e-10, 1e-12, f"{kind}/{mode} grad")


@pytest.mark.device
@pytest.mark.parametrize("kind", sorted(CONFIGS))
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("layout", ["nchw", "channels_last"])
@pytest.mark.parametrize("teacher", [0.3, 1.0])
def test_fast_matches_reference_with_teacher_forcing(kind, mode, layout, teacher, monkeypatch):
    """Fed-back inputs mixed with the external ones: outputs and every gradient (inputs too) match."""
    monkeypatch.setattr(fast, "CHANNELS_LAST_MIN_BATCH", 1 if layout == "channels_last" else 10**9)
    net = make_net(kind)
    vision, motor, init = make_inputs(net, batch=2, steps=6)
    ref = run(net, "reference", mode, 6, vision, motor, init, teacher=teacher)
    got = run(net, "fast", mode, 6, vision, motor, init, teacher=teacher)
    assert_close(ref[0], got[0], 1e-10, 1e-12, f"{kind}/{mode}/β={teacher} output")
    assert_close(ref[1], got[1], 1e-10, 1e-12, f"{kind}/{mode}/β={teacher} grad")


@pytest.mark.device
@pytest.mark.parametrize("impl", ["reference", "fast"])
def test_teacher_forcing_spans_closed_to_open_loop(impl):
    """β = 0 is the closed loop, β = 1 gives the open loop's predictions, in between differs from both."""
    net = make_net("even")
    net.impl = impl
    vision, motor, init = make_inputs(net, batch=2, steps=5)
    with torch.no_grad():
        out = {b: net.rollout(init, 5, "closed", vision, motor, teacher_forcing=b) for b in (0.0, 0.5, 1.0)}
        closed = net.rollout(init, 5, "closed", vision[:, :1], motor[:, :1])
        opened = net.rollout(init, 5, "open", vision, motor)
    torch.testing.assert_close(out[0.0].vision, closed.vision, rtol=0, atol=0)
    torch.testing.assert_close(out[1.0].vision, opened.vision, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(out[1.0].motor, opened.motor, rtol=1e-12, atol=1e-12)
    for ref in (closed, opened):
        assert (out[0.5].vision[:, 1:] - ref.vision[:, 1:]).abs().max() > 1e-3
    with pytest.raises(ValueError, match="teacher_forcing"):
        net.rollout(init, 5, "closed", vision, motor, teacher_forcing=1.5)
    with pytest.raises(ValueError, match="needs 5 external vision steps"):
        net.rollout(init, 5, "closed", vision[:, :1], motor, teacher_forcing=0.5)


@pytest.mark.device
@pytest.mark.parametrize("record", [(), ("VF",), ("PM", "VS")])
def test_fast_matches_reference_partial_record(record):
    net = make_net("tiny")
    vision, motor, init = make_inputs(net, batch=3, steps=5)
    ref = run(net, "reference", "closed", 5, vision, motor, init, record=record)
    got = run(net, "fast", "closed", 5, vision, motor, init, record=record)
    assert_close(ref[0], got[0], 1e-10, 1e-12, "output")
    assert_close(ref[1], got[1], 1e-10, 1e-12, "grad")


@pytest.mark.device
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("batch", [2, 5])  # NCHW and channels_last paths
def test_fast_matches_reference_table1_float32(mode, batch):
    net = make_net("table1", dtype=torch.float32)
    vision, motor, init = make_inputs(net, batch=batch, steps=4)
    ref = run(net, "reference", mode, 4, vision, motor, init, record=("VF", "VM", "PS"))
    got = run(net, "fast", mode, 4, vision, motor, init, record=("VF", "VM", "PS"))
    assert_close(ref[0], got[0], 1e-4, 2e-5, f"table1/{mode} output")
    for k in ref[1]:  # gradients: relative to each tensor's scale
        a, b = ref[1][k], got[1][k]
        if a is None:
            continue
        scale = a.abs().max().clamp_min(1e-6)
        assert ((a - b).abs().max() / scale).item() < 1e-3, f"table1/{mode} grad {k}"


@pytest.mark.device
def test_table1_float64_exact():
    net = make_net("table1")
    vision, motor, init = make_inputs(net, batch=2, steps=3)
    ref = run(net, "reference", "closed", 3, vision, motor, init)
    got = run(net, "fast", "closed", 3, vision, motor, init)
    assert_close(ref[0], got[0], 1e-10, 1e-12, "output")
    assert_close(ref[1], got[1], 1e-9, 1e-12, "grad")


@pytest.mark.device
def test_state_with_context_activations():
    """A State whose v is not tanh(u) (ERS window starts): both u and v are inputs."""
    net = make_net("even")
    vision, motor, init = make_inputs(net, batch=2, steps=4)
    ref = run(
        net,
        "reference",
        "closed",
        4,
        vision,
        motor,
        init,
        state_v=lambda u: {k: context_activation(x) for k, x in u.items()},
    )
    got = run(
        net,
        "fast",
        "closed",
        4,
        vision,
        motor,
        init,
        state_v=lambda u: {k: context_activation(x) for k, x in u.items()},
    )
    assert_close(ref[0], got[0], 1e-10, 1e-12, "output")
    assert_close(ref[1], got[1], 1e-10, 1e-12, "grad")


def ers_like(net: PVMDNN, impl: str, window: int, batch: int, iterations: int = 3):
    """Weights frozen, Adam on the initial states only (as ERS does)."""
    net.impl = impl
    vision, motor, init = make_inputs(net, batch, window)
    u = {k: x.clone().requires_grad_(True) for k, x in init.items()}
    opt = torch.optim.Adam(list(u.values()), lr=0.1)
    for p in net.weights():
        p.requires_grad_(False)
    grads = []
    try:
        for _ in range(iterations):
            opt.zero_grad()
            r = net.rollout(u, window, "closed", vision[:, :1], motor[:, :1])
            e_v, e_p = prediction_errors(r, vision[:, 1:], motor[:, 1:])
            (e_v + e_p).sum().backward()
            grads.append({k: x.grad.clone() for k, x in u.items()})
            opt.step()
        assert all(p.grad is None for p in net.weights())
    finally:
        for p in net.weights():
            p.requires_grad_(True)
    return grads, {k: x.detach() for k, x in u.items()}


@pytest.mark.device
@pytest.mark.parametrize("kind", ["tiny", "table1"])
def test_ers_like_gradients_only_to_initial_states(kind):
    net = make_net(kind)
    g_ref, u_ref = ers_like(net, "reference", 6, 2)
    g_fast, u_fast = ers_like(net, "fast", 6, 2)
    for a, b in zip(g_ref, g_fast):
        assert_close(a, b, 1e-9, 1e-11, "ERS grad")
    assert_close(u_ref, u_fast, 1e-9, 1e-11, "ERS states")


@pytest.mark.device
def test_no_grad_rollout_and_continuation():
    """Generation without autograd, and continuing from the final state with gradients."""
    net = make_net("tiny")
    vision, motor, init = make_inputs(net, batch=2, steps=8)
    outs = {}
    for impl in ("reference", "fast"):
        net.impl = impl
        with torch.no_grad():
            a = net.rollout(init, 8, "closed", vision, motor, record="all")
        u0 = {k: x.clone().requires_grad_(True) for k, x in init.items()}
        r1 = net.rollout(u0, 3, "open", vision, motor)
        r2 = net.rollout(r1.final, 4, "closed", vision[:, 3:], motor[:, 3:], record=("VS",))
        (r2.vision.pow(2).sum() + r2.activations["VS"].sum() + r2.motor_log.sum()).backward()
        outs[impl] = (
            {"vision": a.vision, "motor_log": a.motor_log, **{k: a.activations[k] for k in LAYERS}},
            {k: u0[k].grad for k in LAYERS},
        )
    assert_close(outs["reference"][0], outs["fast"][0], 1e-10, 1e-12, "no-grad rollout")
    assert_close(outs["reference"][1], outs["fast"][1], 1e-10, 1e-12, "continued gradient")


@pytest.mark.device
def test_weights_are_not_copied():
    """Derived weights come from the parameters of each call: changing a kernel changes the output."""
    net = make_net("even")
    net.impl = "fast"
    vision, motor, init = make_inputs(net, batch=2, steps=3)
    with torch.no_grad():
        a = net.rollout(init, 3, "closed", vision, motor).vision
        net.visual.k_rec_f.add_(0.1)
        b = net.rollout(init, 3, "closed", vision, motor).vision
        net.impl = "reference"
        c = net.rollout(init, 3, "closed", vision, motor).vision
    assert not torch.allclose(a, b)
    torch.testing.assert_close(b, c, rtol=1e-10, atol=1e-12)


def test_benchmark_smoke(tmp_path):
    benchmark = load_script("benchmark")
    out = tmp_path / "results.json"
    report = benchmark.main(["--tiny", "--quick", "--warmup", "0", "--out", str(out)])
    data = json.loads(out.read_text())
    assert data.keys() == report.keys()
    assert {"config", "results", "ers_b8_over_b1", "peak_rss_mib", "closed_loop_max_abs_diff"} <= data.keys()
    for key in ("train_epoch", "ers_step_b1", "ers_step_b8", "generate"):
        assert {"reference_s", "fast_s", "ratio"} <= data["results"][key].keys()
    assert data["config"]["threads"] == 1
    assert set(data["peak_rss_mib"]) == {"reference", "fast"}
    assert data["closed_loop_max_abs_diff"] < 1e-4
    res = data["results"]
    assert res["train_epoch"]["gflop"] > res["generate"]["gflop"] > 0  # training adds BPTT to the same rollout
    assert 7 < res["ers_step_b8"]["gflop"] / res["ers_step_b1"]["gflop"] < 8.5  # arithmetic grows with the batch
    assert data["matmul_1024_gflops"] > 0


@pytest.mark.slow
def test_benchmark_times_the_compiled_reference(tmp_path):
    benchmark = load_script("benchmark")
    out = tmp_path / "results.json"
    benchmark.main(["--tiny", "--quick", "--warmup", "0", "--no-rss", "--compile", "--out", str(out)])
    compiled = json.loads(out.read_text())["compiled_reference"]
    assert compiled["closed_loop_max_abs_diff"] < 1e-4  # the compiled step computes the same equations
    for key in ("train_epoch", "ers_step_b1", "generate"):
        r = compiled[key]
        assert r["reference_s"] > 0 and r["compiled_s"] > 0 and r["first_call_s"] > 0


def test_deepcopied_network():
    """deepcopy of a network (as the benchmark does) keeps both implementations working."""
    net = make_net("tiny")
    other = copy.deepcopy(net)
    other.impl = "fast"
    vision, motor, init = make_inputs(net, batch=2, steps=3)
    with torch.no_grad():
        torch.testing.assert_close(
            other.rollout(init, 3, "closed", vision, motor).vision,
            net.rollout(init, 3, "closed", vision, motor).vision,
            rtol=1e-10,
            atol=1e-12,
        )

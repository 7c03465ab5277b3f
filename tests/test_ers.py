"""Tests of the error regression scheme and the sensory-entrainment baselines (tiny network)."""

from __future__ import annotations

import copy
import math

import pytest
import torch
from conftest import TEST_DEVICE

from pvmdnn.config import ProprioceptivePathwayConfig, VisualPathwayConfig
from pvmdnn.ers import (
    ErrorRegression,
    ERSConfig,
    ERSDivergenceError,
    StateSubspace,
    SubspaceCoordinates,
    entrain,
    nearest_state_penalty,
)
from pvmdnn.network import PVMDNN, prediction_errors

torch.set_num_threads(1)

N_SEQ, LENGTH = 3, 10


def tiny_network() -> PVMDNN:
    visual = VisualPathwayConfig(channels=(2, 3, 4), kernels=(3, 3, 3), strides=(1, 2, 2))
    return PVMDNN((12, 16), 2, 10, 4, visual, ProprioceptivePathwayConfig(units=(6, 5, 4)))


def smooth_sequences(n: int, length: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Moving gratings (n, T, 12, 16) in (-1, 1); softmax codes of two smooth joint angles (n, T, 2, 10)."""
    t = torch.arange(length, dtype=torch.float32)
    yy, xx = torch.meshgrid(torch.linspace(-1, 1, 12), torch.linspace(-1, 1, 16), indexing="ij")
    vision = torch.stack(
        [0.8 * torch.sin(3 * xx * (1 + 0.3 * i) + 2 * yy + 0.5 * (1 + 0.5 * i) * t.view(-1, 1, 1)) for i in range(n)]
    )
    angles = torch.stack(
        [
            torch.stack([60 + 40 * torch.sin(0.4 * (1 + 0.3 * i) * t), 60 + 40 * torch.cos(0.3 * t + i)], -1)
            for i in range(n)
        ]
    )  # (n, T, 2) degrees
    refs = torch.linspace(0, 120, 10)
    motor = torch.softmax(-((angles.unsqueeze(-1) - refs) ** 2) / (2 * (120 / 9) ** 2), -1)
    return vision, motor


@pytest.fixture(scope="module")
def trained():
    """A tiny network trained briefly (closed loop, E_V + E_P) on 3 smooth sequences."""
    torch.manual_seed(0)
    net = tiny_network()
    vision, motor = smooth_sequences(N_SEQ, LENGTH)
    opt = torch.optim.Adam(net.parameters(), lr=0.02)
    index = torch.arange(N_SEQ)
    for _ in range(80):
        r = net.rollout(net.learned_initial_internal(index), LENGTH - 1, "closed", vision, motor)
        e_v, e_p = prediction_errors(r, vision[:, 1:], motor[:, 1:])
        opt.zero_grad()
        (e_v + e_p).sum().backward()
        opt.step()
    net.zero_grad(set_to_none=True)
    return net, vision, motor


@pytest.fixture(scope="module")
def trained_on_device(trained):
    """``trained`` on ``TEST_DEVICE`` (the tests marked ``device``; see tests/conftest.py)."""
    net, vision, motor = trained
    return copy.deepcopy(net).to(TEST_DEVICE), vision.to(TEST_DEVICE), motor.to(TEST_DEVICE)


def small_config(**kw) -> ERSConfig:
    return ERSConfig.from_mapping({"window": 3, "iterations": 5, "lr": 0.1, **kw})  # the flat layout, upgraded


def test_ers_lowers_window_error(trained):
    net, vision, motor = trained
    w = 4
    ers = ErrorRegression(net, ERSConfig(window=w, iterations=15, lr=0.1, modality="both"))
    res = ers.run(vision[:1], motor[:1], steps=8)
    assert res.window_error.shape == (1, 8)
    assert res.window_start.tolist() == [0, 0, 0, 0, 0, 1, 2, 3]
    assert res.window_error[0, 0] == 0  # empty window at t = 0
    # Optimisation never ends above the warm-started start of the step, and lowers it on average.
    assert (res.window_error[:, 1:] <= res.window_error_initial[:, 1:] + 1e-4).all()
    assert res.window_error[:, 1:].sum() < 0.9 * res.window_error_initial[:, 1:].sum()
    # At t = W the window is frames 1..W from the (optimised) sequence start: compare with
    # the closed loop from the neutral states u = 0 over the same window.
    with torch.no_grad():
        r = net.rollout(net.neutral_initial_internal(1), w, "closed", vision[:1], motor[:1])
    e_v, e_p = prediction_errors(r, vision[:1, 1 : w + 1], motor[:1, 1 : w + 1])
    assert res.window_error[0, w] < 0.5 * (e_v + e_p)[0]
    # The weighted error is the sum of the unweighted components for "both".
    torch.testing.assert_close(res.window_error, res.window_vision_error + res.window_motor_error)


def test_only_initial_states_change(trained):
    net, vision, motor = trained
    before = copy.deepcopy(net.state_dict())
    net.visual.b_out.requires_grad_(False)  # a frozen flag must be restored as it was
    try:
        ErrorRegression(net, small_config(modality="both")).run(vision[:2], motor[:2], steps=5)
        after = net.state_dict()
        assert before.keys() == after.keys()
        for k in before:
            assert torch.equal(before[k], after[k]), k
        assert net.visual.b_out.requires_grad is False
        assert all(p.requires_grad for n, p in net.named_parameters() if n != "visual.b_out")
        assert all(p.grad is None for p in net.parameters())
    finally:
        net.visual.b_out.requires_grad_(True)


def test_result_fields(trained):
    net, vision, motor = trained
    res = ErrorRegression(net, small_config()).run(vision, motor, record="all")
    b, t = N_SEQ, LENGTH
    assert res.vision.shape == (b, t, 12, 16) and res.motor.shape == (b, t, 2, 10)
    torch.testing.assert_close(res.motor.sum(-1), torch.ones(b, t, 2))
    for k in ("VF", "VM", "VS", "PF", "PM", "PS"):
        assert res.activations[k].shape == (b, t, *net.layer_shape(k))
    assert res.weights.tolist() == [[1.0, 0.0]] * b
    # One-step-ahead errors: entry t against frame t+1; the last has no target.
    assert torch.isnan(res.vision_error[:, -1]).all() and torch.isfinite(res.vision_error[:, :-1]).all()
    e_v = (vision[:, 1:] - res.vision[:, :-1]).pow(2).flatten(2).sum(2)
    torch.testing.assert_close(res.vision_error[:, :-1], e_v)
    assert set(res.final_window_initial) == set(res.activations)
    sub = res.select(slice(1, 2))
    assert sub.vision.shape == (1, t, 12, 16) and sub.window_start is res.window_start


@pytest.mark.device
def test_zero_weights_reproduce_the_closed_loop(trained_on_device):
    """Without minimisation the sliding warm start must reproduce one closed-loop trajectory.

    In float64: in float32 the window's re-rollouts and the single rollout may differ by rounding
    (about 1e-6 after 8 steps since the strided V_M -> V_S conv runs on the native kernel at batch 1).
    """
    net, vision, motor = trained_on_device
    net = copy.deepcopy(net).double()
    vision, motor = vision.double(), motor.double()
    ers = ErrorRegression(net, small_config(window=2, iterations=2))
    res = ers.run(
        vision, motor, steps=8, modality=torch.zeros(N_SEQ, 2, dtype=torch.float64, device=TEST_DEVICE), record="all"
    )
    with torch.no_grad():
        r = net.rollout(net.neutral_initial_internal(N_SEQ), 8, "closed", vision, motor, record="all")
    torch.testing.assert_close(res.vision, r.vision, rtol=0, atol=1e-12)
    torch.testing.assert_close(res.motor, r.motor, rtol=0, atol=1e-12)
    for k, x in r.activations.items():
        torch.testing.assert_close(res.activations[k], x, rtol=0, atol=1e-12)


@pytest.mark.device
@pytest.mark.parametrize("dtype,atol", [(torch.float64, 1e-10), (torch.float32, 1e-4)])
def test_batched_equals_one_by_one(trained_on_device, dtype, atol):
    # float32: Adam's normalised step amplifies summation-order differences of batched vs
    # single convolutions (~1e-5); float64 shows the elements are exactly independent.
    net, vision, motor = trained_on_device
    net = copy.deepcopy(net).to(dtype)
    vision, motor = vision.to(dtype), motor.to(dtype)
    ers = ErrorRegression(net, small_config(modality="vision"))
    batched = ers.run(vision, motor, steps=6)
    for i in range(N_SEQ):
        one = ers.run(vision[i : i + 1], motor[i : i + 1], steps=6)
        for name in ("vision", "motor", "window_error", "window_error_initial"):
            torch.testing.assert_close(getattr(batched, name)[i : i + 1], getattr(one, name), rtol=0, atol=atol)
        for k, x in one.activations.items():
            torch.testing.assert_close(batched.activations[k][i : i + 1], x, rtol=0, atol=atol)


@pytest.mark.device
def test_two_conditions_in_one_batch(trained_on_device):
    net, vision, motor = trained_on_device
    net = copy.deepcopy(net).double()
    v, m = vision[:1].double().expand(2, -1, -1, -1), motor[:1].double().expand(2, -1, -1, -1)
    ers = ErrorRegression(net, small_config())
    both = ers.run(v, m, steps=6, modality=["vision", "motor"])
    assert both.weights.tolist() == [[1.0, 0.0], [0.0, 1.0]]
    for i, cond in enumerate(("vision", "motor")):
        alone = ers.run(v[:1], m[:1], steps=6, modality=cond)
        torch.testing.assert_close(both.vision[i : i + 1], alone.vision, rtol=0, atol=1e-10)
        torch.testing.assert_close(both.window_error[i : i + 1], alone.window_error, rtol=0, atol=1e-10)
    assert not torch.allclose(both.vision[0], both.vision[1])


def test_unobserved_modality_does_not_leak(trained):
    """In the visual condition only frame 0 of proprioception is read (the home position)."""
    net, vision, motor = trained
    other = motor.clone()
    other[:, 1:] = motor[:, 1:].flip(-1)
    ers = ErrorRegression(net, small_config(window=2, modality="vision"))
    a = ers.run(vision[:1], motor[:1], steps=6)
    b = ers.run(vision[:1], other[:1], steps=6)
    torch.testing.assert_close(a.vision, b.vision, rtol=0, atol=0)
    torch.testing.assert_close(a.window_error, b.window_error, rtol=0, atol=0)
    # Feeding the observed frame s to the window's first step instead does read it.
    cfg = small_config(window=2, modality="vision", unobserved_first_input="observation")
    c = ErrorRegression(net, cfg).run(vision[:1], motor[:1], steps=6)
    d = ErrorRegression(net, cfg).run(vision[:1], other[:1], steps=6)
    # (Vision cannot differ yet: P^s reaches V_O first at step s+5, via P_F, P_M, P_S, V_S, V_M, V_F.)
    assert not torch.equal(c.motor, d.motor)


def test_keep_moments_and_progress(trained):
    net, vision, motor = trained
    calls = []
    fresh = ErrorRegression(net, small_config()).run(vision[:1], motor[:1], steps=5)
    kept = ErrorRegression(net, small_config(keep_moments=True)).run(
        vision[:1], motor[:1], steps=5, progress=lambda t, n, e: calls.append((t, n, e.shape))
    )
    assert calls == [(t, 5, (1,)) for t in range(5)]
    torch.testing.assert_close(kept.vision[:, :2], fresh.vision[:, :2])  # t=0 no update; t=1 first Adam
    assert not torch.allclose(kept.vision[:, 2:], fresh.vision[:, 2:])
    assert torch.isfinite(kept.window_error).all()


@pytest.mark.parametrize("modality,external,closed", [("vision", "vision", "motor"), ("motor", "motor", "vision")])
def test_entrainment_uses_only_the_named_modality(trained, modality, external, closed):
    net, vision, motor = trained
    inputs = {"vision": vision, "motor": motor}
    base = entrain(net, vision, motor, modality)
    assert base.window_error is None and base.vision.shape == (N_SEQ, LENGTH, 12, 16)
    # Changing the closed-loop modality's external frames (after frame 0) changes nothing.
    changed = dict(inputs)
    changed[closed] = inputs[closed].clone()
    changed[closed][:, 1:] = inputs[closed][:, 1:].flip(-1)
    same = entrain(net, changed["vision"], changed["motor"], modality)
    torch.testing.assert_close(same.vision, base.vision, rtol=0, atol=0)
    torch.testing.assert_close(same.motor, base.motor, rtol=0, atol=0)
    # Changing the external modality does.
    changed = dict(inputs)
    changed[external] = inputs[external].clone()
    changed[external][:, 1:] = inputs[external][:, 1:].flip(-1)
    diff = entrain(net, changed["vision"], changed["motor"], modality)
    assert not torch.allclose(diff.vision[:, 1:], base.vision[:, 1:])
    # Entrainment is the rollout from neutral states in the matching mode.
    mode = f"{external}_external"
    with torch.no_grad():
        r = net.rollout(net.neutral_initial_internal(N_SEQ), LENGTH, mode, vision, motor)
    torch.testing.assert_close(base.vision, r.vision)


@pytest.mark.parametrize(
    "kwargs,key",
    [
        ({"window": 0}, "window"),
        ({"window": 2.5}, "window"),
        ({"iterations": 0}, "iterations"),
        ({"lr": 0.0}, "lr"),
        ({"lr": -1.0}, "lr"),
        ({"lr": math.nan}, "lr"),
        ({"modality": "touch"}, "modality"),
        ({"vision_weight": -1.0}, "vision_weight"),
        ({"motor_weight": math.inf}, "motor_weight"),
        ({"window_start_activation": "relu"}, "window_start_activation"),
        ({"unobserved_first_input": "zeros"}, "unobserved_first_input"),
        ({"unoptimised_start": "zeros"}, "unoptimised_start"),
        ({"unoptimised_start": {"touch": "neutral"}}, "unoptimised_start"),
        ({"unoptimised_start": {"motor": "zeros"}}, "extensions.motor.unoptimised_start"),
        ({"layers": ()}, "layers"),
        ({"layers": ("VS", "VX")}, "layers"),
        ({"layers": {"touch": ("VS",)}}, "layers"),
        ({"layers": {"motor": ()}}, "extensions.motor.layers"),
        ({"start_layers": ("VS", "VX")}, "start_layers"),
        ({"start_layers": {"touch": ("VS",)}}, "start_layers"),
        ({"layers": {"motor": ("PF", "PM", "PS")}, "start_layers": {"motor": ("VS", "PS")}}, "start_layers"),
        ({"layers": ("VS", "PS"), "start_layers": ("VF",)}, "start_layers"),
        ({"subspace": {"VX": 4}}, "extensions.subspace"),
        ({"subspace": {"VS": 0}}, "extensions.subspace.VS"),
        ({"subspace": {"motor": {"VS": 2.5}}}, "extensions.motor.subspace.VS"),
        ({"subspace": {"motor": "VS"}}, "extensions.motor.subspace"),
        ({"subspace": {"motor": {"VS": 4}}, "layers": {"motor": ("PF", "PM", "PS")}}, "extensions.motor.subspace"),
        ({"subspace_scale": 0.0}, "subspace_scale"),
        ({"subspace_scale": math.nan}, "subspace_scale"),
        ({"subspace": {"VS": 4}, "subspace_prior": -1.0}, "subspace_prior"),
        ({"subspace": {"VS": 4}, "subspace_prior": math.inf}, "subspace_prior"),
        ({"subspace_prior": 1.0}, "subspace_prior"),  # a pull towards training states needs the subspace
        ({"subspace": {}, "subspace_prior": 1.0}, "subspace_prior"),
        ({"start_intentions": "yes"}, "start_intentions"),
        ({"start_intentions": {"touch": True}}, "start_intentions"),
        ({"start_intentions": {"motor": 1}}, "extensions.motor.start_intentions"),
        ({"proposals": "yes"}, "extensions.proposals"),
        ({"proposals": {"touch": True}}, "extensions.proposals"),
        ({"proposal_candidates": 0}, "extensions.proposal_candidates"),
    ],
)
def test_config_validation(kwargs, key):
    with pytest.raises(ValueError, match=key):
        ERSConfig.from_mapping(kwargs)


def test_run_argument_validation(trained):
    net, vision, motor = trained
    ers = ErrorRegression(net, small_config())
    with pytest.raises(ValueError, match="steps"):
        ers.run(vision, motor, steps=LENGTH + 1)
    with pytest.raises(ValueError, match="modalities"):
        ers.run(vision, motor, modality=["vision"])
    with pytest.raises(ValueError, match="shape"):
        ers.run(vision, motor, modality=torch.ones(N_SEQ, 3))
    with pytest.raises(ValueError, match="layers"):
        ers.run(vision, motor, record=("VX",))
    with pytest.raises(ValueError, match="motor"):
        ers.run(vision, motor[:, :, :1])


def test_nan_observation_raises_divergence(trained):
    net, vision, motor = trained
    poisoned = vision[:1].clone()
    poisoned[:, 3] = math.nan  # first a target at t = 3 (window frames s+1..t)
    with pytest.raises(ERSDivergenceError, match="t=3") as info:
        ErrorRegression(net, small_config(modality="vision")).run(poisoned, motor[:1], steps=6)
    assert info.value.step == 3


def test_huge_learning_rate_raises_divergence(trained):
    net, vision, motor = trained
    with pytest.raises(ERSDivergenceError, match="ers.lr"):
        ErrorRegression(net, small_config(lr=1e38)).run(vision[:1], motor[:1], steps=4)


def test_nan_in_unused_modality_is_harmless(trained):
    net, vision, motor = trained
    unobserved = motor[:1].clone()
    unobserved[:, 1:] = math.nan  # only frame 0 (the home position) is known
    res = ErrorRegression(net, small_config(modality="vision")).run(vision[:1], unobserved, steps=6)
    assert torch.isfinite(res.window_error).all() and torch.isfinite(res.vision).all()
    assert torch.isnan(res.window_motor_error[:, 1:]).all()  # reported honestly


def test_inference_mode_is_refused(trained):
    net, vision, motor = trained
    with torch.inference_mode(), pytest.raises(RuntimeError, match="inference_mode=False"):
        ErrorRegression(net, small_config()).run(vision[:1], motor[:1], steps=3)


def test_works_under_no_grad(trained):
    net, vision, motor = trained
    ers = ErrorRegression(net, small_config(modality="both"))
    with torch.no_grad():
        res = ers.run(vision[:1], motor[:1], steps=4)
    assert (res.window_error[:, 1:] < res.window_error_initial[:, 1:]).all()


def test_only_the_chosen_layers_initial_states_are_optimised(trained):
    net, vision, motor = trained
    steps = 4  # t < W: the window never slides, so unoptimised layers stay at the neutral U_0 = 0
    res = ErrorRegression(net, small_config(window=6, modality="motor", layers=("VS", "PS"))).run(
        vision[:1], motor[:1], steps=steps
    )
    final = res.final_window_initial
    for k in ("VF", "VM", "PF", "PM"):
        assert torch.equal(final[k], torch.zeros_like(final[k])), k
    for k in ("VS", "PS"):
        assert final[k].abs().sum() > 0, k
    assert (res.window_error[:, 1:] <= res.window_error_initial[:, 1:] + 1e-4).all()
    everything = ErrorRegression(net, small_config(window=6, modality="motor")).run(vision[:1], motor[:1], steps=steps)
    assert everything.final_window_initial["VM"].abs().sum() > 0  # the default optimises all six


@pytest.mark.device
def test_per_condition_layers_in_one_batch_match_each_condition_alone(trained_on_device):
    net, vision, motor = trained_on_device
    net = copy.deepcopy(net).double()
    v, m = vision[:1].double().expand(2, -1, -1, -1), motor[:1].double().expand(2, -1, -1, -1)
    layers = {"vision": ("VF", "VM", "VS", "PS"), "motor": ("PF", "PM", "PS")}
    config = small_config(layers=layers)
    assert config.optimised_layers == ("VF", "VM", "VS", "PF", "PM", "PS")
    both = ErrorRegression(net, config).run(v, m, steps=7, modality=["vision", "motor"])
    for i, cond in enumerate(("vision", "motor")):
        alone = ErrorRegression(net, small_config(layers=layers[cond])).run(v[:1], m[:1], steps=7, modality=cond)
        torch.testing.assert_close(both.vision[i : i + 1], alone.vision, rtol=0, atol=1e-10)
        torch.testing.assert_close(both.motor[i : i + 1], alone.motor, rtol=0, atol=1e-10)
        for k, x in alone.final_window_initial.items():
            torch.testing.assert_close(both.final_window_initial[k][i : i + 1], x, rtol=0, atol=1e-10)
    plain = ErrorRegression(net, small_config()).run(v[1:], m[1:], steps=7, modality="motor")
    assert not torch.allclose(both.motor[1:], plain.motor)  # the mapping did change the motor condition


def test_unoptimised_layers_restart_from_neutral_at_every_window_start(trained):
    net, vision, motor = trained
    net = copy.deepcopy(net).double()
    v, m = vision[:1].double().expand(2, -1, -1, -1), motor[:1].double().expand(2, -1, -1, -1)
    layers = {"vision": ("VF", "VM", "VS"), "motor": ("PF", "PM", "PS")}
    steps = 8  # W = 3: the window slides five times
    carry = ErrorRegression(net, small_config(layers=layers)).run(v, m, steps=steps, modality=["vision", "motor"])
    neutral = ErrorRegression(net, small_config(layers=layers, unoptimised_start="neutral")).run(
        v, m, steps=steps, modality=["vision", "motor"]
    )
    pathways = (("VF", "VM", "VS"), ("PF", "PM", "PS"))
    for i, (own, other) in enumerate((pathways, pathways[::-1])):
        for k in other:  # the unobserved pathway's U_s: carried over by default, neutral with "neutral"
            assert carry.final_window_initial[k][i].abs().sum() > 0, k
            assert torch.equal(neutral.final_window_initial[k][i], torch.zeros_like(neutral.final_window_initial[k][i]))
        for k in own:
            assert neutral.final_window_initial[k][i].abs().sum() > 0, k
    # Until the window first slides (t <= W) both start every layer from neutral and agree exactly.
    torch.testing.assert_close(neutral.vision[:, :4], carry.vision[:, :4], rtol=0, atol=1e-12)
    assert not torch.allclose(neutral.motor[:, 4:], carry.motor[:, 4:])
    # Batched conditions stay independent with the restart too.
    alone = ErrorRegression(net, small_config(layers=layers["motor"], unoptimised_start="neutral")).run(
        v[1:], m[1:], steps=steps, modality="motor"
    )
    torch.testing.assert_close(neutral.vision[1:], alone.vision, rtol=0, atol=1e-10)


def test_unoptimised_start_per_modality(trained):
    """{"vision": "carry", "motor": "neutral"}: each condition of one batch as if run with its own setting."""
    net, vision, motor = trained
    net = copy.deepcopy(net).double()
    v, m = vision[:1].double().expand(2, -1, -1, -1), motor[:1].double().expand(2, -1, -1, -1)
    layers = {"vision": ("VF", "VM", "VS"), "motor": ("PF", "PM", "PS")}
    mixed = ErrorRegression(
        net, small_config(layers=layers, unoptimised_start={"vision": "carry", "motor": "neutral"})
    ).run(v, m, steps=8, modality=["vision", "motor"])
    for i, (modality, start) in enumerate((("vision", "carry"), ("motor", "neutral"))):
        alone = ErrorRegression(net, small_config(layers=layers[modality], unoptimised_start=start)).run(
            v[i : i + 1], m[i : i + 1], steps=8, modality=modality
        )
        torch.testing.assert_close(mixed.vision[i : i + 1], alone.vision, rtol=0, atol=1e-10)
        torch.testing.assert_close(mixed.motor[i : i + 1], alone.motor, rtol=0, atol=1e-10)
    # The visual pathway of the motor condition restarts from neutral, the vision condition's P carries on.
    assert torch.equal(mixed.final_window_initial["VS"][1], torch.zeros_like(mixed.final_window_initial["VS"][1]))
    assert mixed.final_window_initial["PS"][0].abs().sum() > 0
    assert ERSConfig.from_mapping({"unoptimised_start": {"motor": "neutral"}}).start_for("vision") == "carry"


def test_start_layers_hold_layers_back_until_the_window_slides(trained):
    """start_layers {motor: PF, PM, PS} with layers {motor: VS, PF, PM, PS}: V_S joins once s > 0."""
    net, vision, motor = trained
    net = copy.deepcopy(net).double()
    v, m = vision[:1].double(), motor[:1].double()
    full = ("VS", "PF", "PM", "PS")
    config = small_config(layers={"motor": full}, start_layers={"motor": ("PF", "PM", "PS")})
    assert config.start_layers_for("motor") == ("PF", "PM", "PS")
    assert config.start_layers_for("vision") == config.layers_for("vision")  # left out: its layers
    steps = 8  # W = 3: windows start at s = 0 for t <= 3, then slide five times
    held = ErrorRegression(net, config).run(v, m, steps=steps, modality="motor")
    without = ErrorRegression(net, small_config(layers=("PF", "PM", "PS"))).run(v, m, steps=steps, modality="motor")
    always = ErrorRegression(net, small_config(layers=full)).run(v, m, steps=steps, modality="motor")
    # While s = 0 it is exactly the run that never optimises V_S ...
    torch.testing.assert_close(held.vision[:, :4], without.vision[:, :4], rtol=0, atol=1e-12)
    torch.testing.assert_close(held.motor[:, :4], without.motor[:, :4], rtol=0, atol=1e-12)
    assert not torch.allclose(always.vision[:, 1:4], without.vision[:, 1:4])
    # ... and once the window slides, V_S is optimised as well.
    assert not torch.allclose(held.vision[:, 5:], without.vision[:, 5:])
    assert not torch.allclose(held.vision[:, 5:], always.vision[:, 5:])
    early = ErrorRegression(net, config).run(v, m, steps=4, modality="motor").final_window_initial
    assert torch.equal(early["VS"], torch.zeros_like(early["VS"]))  # U_0 of V_S stays neutral at s = 0
    assert early["PS"].abs().sum() > 0
    # One batch with the vision condition: each element as if run alone.
    both = ErrorRegression(
        net,
        small_config(layers={"vision": ("VF", "VM", "VS"), "motor": full}, start_layers={"motor": ("PF", "PM", "PS")}),
    ).run(v.expand(2, -1, -1, -1), m.expand(2, -1, -1, -1), steps=steps, modality=["vision", "motor"])
    torch.testing.assert_close(both.vision[1:], held.vision, rtol=0, atol=1e-10)
    alone = ErrorRegression(net, small_config(layers=("VF", "VM", "VS"))).run(v, m, steps=steps, modality="vision")
    torch.testing.assert_close(both.vision[:1], alone.vision, rtol=0, atol=1e-10)


def test_state_subspace_holds_the_principal_directions_scaled_by_their_standard_deviations():
    """Σ_j d_j d_jᵀ over all directions is the states' covariance; the columns are orthogonal, by decreasing σ."""
    torch.manual_seed(1)
    mix = torch.randn(3, 6, dtype=torch.float64) * torch.tensor([[3.0], [1.0], [0.3]], dtype=torch.float64)
    x = (torch.randn(4, 50, 3, dtype=torch.float64) @ mix).view(4, 50, 1, 2, 3)  # (N, T, C, H, W): rank 3 in 6-D
    sub = StateSubspace.from_states({"VS": x}, {"VS": 5})
    d = sub.directions["VS"]
    assert d.shape == (6, 5)
    flat = x.flatten(2).flatten(0, 1)
    torch.testing.assert_close(d @ d.t(), torch.cov(flat.t(), correction=0), rtol=0, atol=1e-10)
    gram = d.t() @ d
    torch.testing.assert_close(
        gram - torch.diag(torch.diag(gram)), torch.zeros(5, 5, dtype=torch.float64), atol=1e-10, rtol=0
    )
    norms = d.norm(dim=0)
    assert (norms[:3] > 0).all() and (norms[:-1] >= norms[1:]).all()
    assert (norms[3:] < 1e-10).all()  # only three directions carry variance
    few = StateSubspace.from_states({"VS": x[:1, :2]}, {"VS": 5}).directions["VS"]  # two states: one direction
    assert few.shape == (6, 5) and torch.equal(few[:, 2:], torch.zeros(6, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="6 units"):
        StateSubspace.from_states({"VS": x}, {"VS": 7})
    with pytest.raises(ValueError, match="PS"):
        StateSubspace.from_states({"VS": x}, {"PS": 2})


def test_ers_moves_a_subspace_layer_only_along_its_directions(trained):
    net, vision, motor = trained
    net = copy.deepcopy(net).double()
    v, m = vision.double(), motor.double()
    sub = StateSubspace.from_network(net, v, m, {"VS": 3})
    h, w = net.visual.map_sizes["VS"]
    assert sub.directions["VS"].shape == (4 * h * w, 3)  # V_S: 4 maps
    config = small_config(window=6, iterations=20, lr=0.05, modality="motor", subspace={"VS": 3}, subspace_scale=0.5)
    steps = 5  # t < W: every window starts at s = 0 from U_0 = 0, so U_0 is what ERS moved it by
    res = ErrorRegression(net, config, sub).run(v[:1], m[:1], steps=steps)
    moved = res.final_window_initial["VS"].flatten(1)  # (1, D)
    d = sub.directions["VS"]
    coords = torch.linalg.lstsq(d, moved.t()).solution
    torch.testing.assert_close(d @ coords, moved.t(), rtol=0, atol=1e-10)  # inside the span of the directions
    assert moved.abs().sum() > 0
    assert (res.window_error[:, 1:] <= res.window_error_initial[:, 1:] + 1e-6).all()
    free = ErrorRegression(net, small_config(window=6, iterations=20, lr=0.05, modality="motor")).run(
        v[:1], m[:1], steps=steps
    )
    residual = free.final_window_initial["VS"].flatten(1).t()
    residual = residual - d @ torch.linalg.lstsq(d, residual).solution
    assert residual.norm() > 1e-3  # per-unit Adam leaves the subspace
    # Every other layer is optimised per unit as before; the scale changes the steps of the coordinates.
    assert res.final_window_initial["PS"].abs().sum() > 0
    wider = ErrorRegression(net, config.replace(subspace_scale=1.0), sub).run(v[:1], m[:1], steps=steps)
    assert not torch.allclose(wider.final_window_initial["VS"], res.final_window_initial["VS"])


def test_a_per_modality_subspace_leaves_the_other_condition_of_the_batch_as_it_was(trained):
    net, vision, motor = trained
    net = copy.deepcopy(net).double()
    v, m = vision[:1].double().expand(2, -1, -1, -1), motor[:1].double().expand(2, -1, -1, -1)
    sub = StateSubspace.from_network(net, vision.double(), motor.double(), {"VS": 4, "PS": 2})
    config = small_config(subspace={"motor": {"VS": 4, "PS": 2}})
    assert config.subspace_components == {"VS": 4, "PS": 2}
    assert config.subspace_for("vision") == {}
    assert not ERSConfig.from_mapping({"subspace": {}}).subspace_components  # none
    assert not ERSConfig.from_mapping({"subspace": {"motor": {}}}).needs_training_sequences
    steps = 8  # W = 3: the window slides five times, warm-starting the subspace layers too
    both = ErrorRegression(net, config, sub).run(v, m, steps=steps, modality=["vision", "motor"])
    vision_alone = ErrorRegression(net, small_config()).run(v[:1], m[:1], steps=steps, modality="vision")
    motor_alone = ErrorRegression(net, small_config(subspace={"VS": 4, "PS": 2}), sub).run(
        v[1:], m[1:], steps=steps, modality="motor"
    )
    for i, alone in enumerate((vision_alone, motor_alone)):
        torch.testing.assert_close(both.vision[i : i + 1], alone.vision, rtol=0, atol=1e-10)
        torch.testing.assert_close(both.motor[i : i + 1], alone.motor, rtol=0, atol=1e-10)
        for k, x in alone.final_window_initial.items():
            torch.testing.assert_close(both.final_window_initial[k][i : i + 1], x, rtol=0, atol=1e-10)
    plain = ErrorRegression(net, small_config()).run(v[1:], m[1:], steps=steps, modality="motor")
    assert not torch.allclose(both.vision[1:], plain.vision)  # the subspace did change the motor condition


def test_a_subspace_config_needs_a_subspace_with_enough_components(trained):
    net, vision, motor = trained
    with pytest.raises(ValueError, match="StateSubspace.from_network"):
        ErrorRegression(net, small_config(subspace={"VS": 2}))
    small = StateSubspace.from_network(net, vision, motor, {"VS": 2})
    with pytest.raises(ValueError, match="'VS': 3"):
        ErrorRegression(net, small_config(subspace={"VS": 3}), small)
    with pytest.raises(ValueError, match="'PS': 1"):
        ErrorRegression(net, small_config(subspace={"PS": 1}), small)
    ErrorRegression(net, small_config(subspace={"VS": 1}), small)  # fewer components than it holds: fine


def test_nearest_state_penalty_is_the_squared_distance_to_the_nearest_training_state():
    g = torch.Generator().manual_seed(0)
    states = torch.randn(7, 6, generator=g, dtype=torch.float64)
    sub = StateSubspace.from_states({"VS": states.view(1, 7, 1, 2, 3)}, {"VS": 2})
    torch.testing.assert_close(sub.states["VS"], states)  # kept as (N T, D)
    u = torch.randn(3, 1, 2, 3, generator=g, dtype=torch.float64)
    inside = torch.tensor([True, False, True]).view(3, 1, 1, 1)
    total_var = states.var(0).sum()
    coords = {"VS": SubspaceCoordinates(None, inside, None, None, states, total_var)}
    got = nearest_state_penalty({"VS": u}, coords)
    brute = torch.tensor([min(float(((x - m) ** 2).sum()) for m in states) for x in u.flatten(1)], dtype=torch.float64)
    want = brute / total_var * torch.tensor([1.0, 0.0, 1.0], dtype=torch.float64)
    torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-10)
    on_a_state = nearest_state_penalty({"VS": states[4].view(1, 1, 2, 3)}, {"VS": coords["VS"]})
    assert float(on_a_state[0]) < 1e-10


def test_subspace_prior_pulls_the_window_start_towards_the_training_states(trained):
    net, vision, motor = trained
    net = copy.deepcopy(net).double()
    v, m = vision.double(), motor.double()
    sub = StateSubspace.from_network(net, v, m, {"VS": 3})
    config = small_config(window=3, iterations=10, lr=0.1, modality="motor", subspace={"VS": 3}, subspace_scale=2.0)
    steps = 8  # the window slides: V_S starts from the previous trajectory and ERS moves it
    coords = {
        "VS": SubspaceCoordinates(
            None, torch.ones(1, 1, 1, 1, dtype=torch.bool), None, None, sub.states["VS"], sub.states["VS"].var(0).sum()
        )
    }

    def distance(res):
        return float(nearest_state_penalty({"VS": res.final_window_initial["VS"]}, coords)[0])

    free = ErrorRegression(net, config, sub).run(v[1:2], m[1:2], steps=steps)
    pulled = ErrorRegression(net, config.replace(subspace_prior=10.0), sub).run(v[1:2], m[1:2], steps=steps)
    assert distance(pulled) < distance(free)
    # The reported window errors are E_P alone: at t = 1 both runs start from the same neutral state.
    assert pulled.window_error_initial[0, 1] == free.window_error_initial[0, 1]
    assert not torch.allclose(pulled.final_window_initial["VS"], free.final_window_initial["VS"])
    # The penalty needs the training states themselves, not only their directions.
    with pytest.raises(ValueError, match="training states"):
        ErrorRegression(net, config.replace(subspace_prior=1.0), StateSubspace(sub.directions))


def test_start_intentions_start_the_unoptimised_layers_in_the_span_of_the_learned_intentions(trained):
    net, vision, motor = trained
    w = 4
    plain = small_config(window=w, iterations=10, modality="motor", layers={"motor": ("PF", "PM", "PS")})
    mixed = plain.replace(start_intentions={"motor": True})
    ref = ErrorRegression(net, plain).run(vision[1:2], motor[1:2], steps=w)
    res = ErrorRegression(net, mixed).run(vision[1:2], motor[1:2], steps=w)
    # The visual layers, which the motor condition does not optimise, start neutral without the option...
    assert all(float(ref.final_window_initial[k].abs().max()) == 0.0 for k in ("VF", "VM", "VS"))
    # ...and with it from a weighted mean Σ_i π_i U_0^(i) of the learned intentions, one π for all three.
    learned = net.learned_initial_internal(torch.arange(N_SEQ))
    basis = torch.cat([learned[k].detach().flatten(1) for k in ("VF", "VM", "VS")], 1)  # (N, D)
    got = torch.cat([res.final_window_initial[k].flatten(1) for k in ("VF", "VM", "VS")], 1)  # (1, D)
    assert float(got.abs().max()) > 1e-3
    pi = torch.linalg.lstsq(basis.t().double(), got.t().double()).solution  # (N, 1)
    torch.testing.assert_close((basis.t().double() @ pi).t(), got.double(), rtol=1e-5, atol=1e-5)
    # Softmax weights: positive, and summing to 1 with the weight on the network's fourth initial state,
    # which the fixture never trained (it stays at zero, so only the three trained ones show here).
    assert net.num_sequences == N_SEQ + 1
    assert (pi > 0).all() and 0.5 < float(pi.sum()) < 1.0
    assert float(pi.max() - pi.min()) > 1e-3  # moved from the equal weights it starts with
    # The option changes the start windows only: once the window slides, both carry on from a trajectory.
    assert not torch.allclose(res.vision, ref.vision)


def test_start_intentions_recall_the_unobserved_modality_of_a_training_sequence(trained):
    """Observing only a training sequence's joints, the intentions bring its frames back within the first window."""
    net, vision, motor = trained
    w = LENGTH - 1
    config = small_config(window=w, iterations=10, modality="motor", layers={"motor": ("PF", "PM", "PS")})
    errors = {}
    for flag in (False, True):
        res = ErrorRegression(net, config.replace(start_intentions=flag)).run(vision, motor, steps=w)
        errors[flag] = float(res.vision_error[:, 1:].mean())  # frames 2..W, never observed
    assert errors[True] < 0.7 * errors[False]


def test_start_intentions_leave_the_other_conditions_of_a_batch_alone(trained):
    net, vision, motor = trained
    config = small_config(window=3, start_intentions={"motor": True})
    both = ErrorRegression(net, config).run(vision[:2], motor[:2], steps=6, modality=["vision", "motor"])
    alone = ErrorRegression(net, small_config(window=3)).run(vision[:1], motor[:1], steps=6, modality="vision")
    torch.testing.assert_close(both.vision[:1], alone.vision, rtol=1e-5, atol=1e-6)
    motor_alone = ErrorRegression(net, config).run(vision[1:2], motor[1:2], steps=6, modality="motor")
    torch.testing.assert_close(both.vision[1:], motor_alone.vision, rtol=1e-5, atol=1e-6)


# ---------------------------------------------------------------------------- proposals (ERSConfig.proposals)
def _repertoire(net, vision, motor) -> StateSubspace:
    return StateSubspace.from_network(net, vision, motor, {}, keep_runs=True)


def test_proposals_need_the_runs(trained):
    net, vision, motor = trained
    with pytest.raises(ValueError, match="keep_runs=True"):
        ErrorRegression(net, small_config(proposals={"motor": True}))
    with pytest.raises(ValueError, match="keep_runs=True"):
        ErrorRegression(net, small_config(proposals=True), StateSubspace.from_network(net, vision, motor, {"VS": 1}))
    runs = _repertoire(net, vision, motor).runs
    assert runs.vision.shape[:2] == (N_SEQ, LENGTH) and set(runs.internal) == {"VF", "VM", "VS", "PF", "PM", "PS"}
    assert runs.activations == {}  # proposals read only u and the predictions


def test_a_window_observing_frames_jumps_to_the_run_that_predicted_them(trained):
    """ERS on vision: observing primitive 1's own predicted frames from phase p, a window warm-started in
    primitive 0 jumps to primitive 1's state at p, with primitive 1's predicted joints as its first motor input;
    a second call on the same window jumps the same way (propose keeps no state between windows)."""
    net, vision, motor = trained
    rep = _repertoire(net, vision, motor)
    runs, i, p, n = rep.runs, 1, 3, 4
    ers = ErrorRegression(net, small_config(window=n, proposals=True), rep)
    w = ers.modality_weights("vision", 1, vision)
    observed = (w > 0).view(1, 2, 1, 1)
    first_v = runs.vision[[i], p - 1]  # the observed modality: primitive 1's frame p
    first_m = runs.motor[[0], p - 1]  # the warm start's own prediction of frame p
    target_v = runs.vision[[i], p : p + n]
    target_m = torch.zeros(1, n, *motor.shape[2:])
    for _ in range(2):
        params = {k: x[[0], p - 1].clone().requires_grad_(True) for k, x in runs.internal.items()}
        new_v, new_m, jumped = ers.propose(
            params, first_v, first_m, p, target_v, target_m, w, torch.tensor([True]), observed, {}
        )
        assert jumped.tolist() == [True]
        for k, x in params.items():
            torch.testing.assert_close(x[0].detach(), runs.internal[k][i, p - 1])
        torch.testing.assert_close(new_m[0], runs.motor[i, p - 1])
        torch.testing.assert_close(new_v, first_v)


def test_a_window_jumps_to_the_run_that_explains_its_observations(trained):
    """Observing primitive 1's own predicted joints from phase p, a window warm-started in primitive 0 jumps
    to primitive 1's state at p, with primitive 1's own predicted frame p as its first visual input."""
    net, vision, motor = trained
    rep = _repertoire(net, vision, motor)
    runs, i, p, n = rep.runs, 1, 3, 4
    ers = ErrorRegression(net, small_config(window=n, proposals={"motor": True}), rep)
    w = ers.modality_weights(["motor", "motor"], 2, vision)
    # element 0: proposals on; element 1: the same window with proposals off (its condition does not use them)
    params = {k: x[[0, 0], p - 1].clone().requires_grad_(True) for k, x in runs.internal.items()}
    warm = {k: x.detach().clone() for k, x in params.items()}
    first_v = runs.vision[[0, 0], p - 1]  # the warm start's own prediction of frame p
    first_m = runs.motor[[i, i], p - 1]  # the observed modality: primitive 1's frame p
    target_m = runs.motor[[i, i], p : p + n]  # frames p+1..p+n, (2, n, D, S)
    target_v = torch.zeros(2, n, *vision.shape[2:])  # unobserved: cleaned to zeros
    observed = (w > 0).view(2, 2, 1, 1)
    enabled = torch.tensor([True, False])
    new_v, new_m, jumped = ers.propose(params, first_v, first_m, p, target_v, target_m, w, enabled, observed, {})
    assert jumped.tolist() == [True, False]
    for k, x in params.items():
        torch.testing.assert_close(x[0].detach(), runs.internal[k][i, p - 1])
        torch.testing.assert_close(x[1].detach(), warm[k][1])  # untouched
    torch.testing.assert_close(new_v[0], runs.vision[i, p - 1])
    torch.testing.assert_close(new_v[1], first_v[1])
    torch.testing.assert_close(new_m, first_m)  # the observed modality's input stays the observation
    assert torch.equal(first_v, runs.vision[[0, 0], p - 1])  # the caller's tensors are not written to
    # From the state it jumped to the window reproduces the run's predictions: no error left.
    with torch.no_grad():
        r = net.rollout(ers._window_state(params, p), n, "closed", new_v.unsqueeze(1), new_m.unsqueeze(1))
        e = ers._window_error(r, n, target_v, target_m, w)
    assert float(e[0]) < 1e-4 < float(e[1])


def test_proposals_recall_the_frames_of_a_primitive_that_starts_mid_sequence(trained):
    """A test sequence switching from primitive 0's run to primitive 2's (the network's own closed-loop runs):
    ERS on the joints alone, with proposals, recalls the unseen frames after the switch far better."""
    net, vision, motor = trained
    rep = _repertoire(net, vision, motor)
    runs, w, cut = rep.runs, 3, 4
    # frame j+1 is what the run predicted at step j; frame 0 the home frame both runs started from
    seen_v = torch.cat([vision[:1, :1], runs.vision[:1, : cut - 1], runs.vision[2:3, cut - 1 : LENGTH - 1]], 1)
    seen_m = torch.cat([motor[:1, :1], runs.motor[:1, : cut - 1], runs.motor[2:3, cut - 1 : LENGTH - 1]], 1)
    config = small_config(window=w, iterations=5, modality="motor", layers={"motor": ("PF", "PM", "PS")})
    errors = {}
    for flag in (False, True):
        ers = ErrorRegression(net, config.replace(proposals=flag), rep)
        res = ers.run(seen_v, seen_m, steps=LENGTH - 1)
        errors[flag] = float(res.vision_error[:, cut + w :].mean())  # frames the window saw only primitive 2 for
        if flag:
            assert not bool(res.proposal_accepted[:, : w + 1].any())  # no proposals while the window starts at 0
            assert bool(res.proposal_accepted.any())
    assert errors[True] < 0.5 * errors[False]


@pytest.mark.parametrize(
    "extensions,key",
    [
        ({"motor": {"subspace": {"PM": 0}}}, r"model\.ers\.extensions\.motor\.subspace\.PM"),
        ({"vision": {"layers": ["VX"]}}, r"model\.ers\.extensions\.vision\.layers"),
        ({"touch": {"layers": ["VS"]}}, r"model\.ers\.extensions: unknown keys \['touch'\]"),
        ({"motor": {"window": 3}}, r"model\.ers\.extensions\.motor: unknown keys \['window'\]"),
        ({"motor": {"layers": ["PS"], "start_layers": ["VS"]}}, r"model\.ers\.extensions\.motor\.start_layers"),
        ({"layers": ["PS"], "motor": {"subspace": {"VS": 2}}}, r"model\.ers\.extensions\.motor\.subspace"),
        ({"subspace_prior": 1.0}, r"model\.ers\.extensions\.subspace_prior"),
        ({"budget_ms": -1.0}, r"model\.ers\.extensions\.budget_ms"),
        ("fast", r"model\.ers\.extensions must be a mapping"),
    ],
)
def test_extensions_validation_names_the_key_path(extensions, key):
    with pytest.raises(ValueError, match=key):
        ERSConfig(extensions=extensions)


def test_a_condition_block_wins_over_the_extensions_level_and_replace_sets_every_condition():
    config = ERSConfig(extensions={"proposals": True, "layers": ["VS", "PS"], "vision": {"proposals": False}})
    assert [config.proposals_for(m) for m in ("vision", "motor", "both")] == [False, True, True]
    assert config.layers_for("vision") == ("VS", "PS") and config.start_layers_for("motor") == ("VS", "PS")
    assert ERSConfig().resolved() == ERSConfig(extensions={}).resolved()  # an empty block is the paper's ERS
    everywhere = config.replace(proposals=False)  # one value: every condition, the blocks' values dropped
    assert not everywhere.uses_proposals and everywhere.extensions.vision.proposals is None
    per = config.replace(proposals={"motor": True})  # the flat layout's mapping: the conditions named, else off
    assert [per.proposals_for(m) for m in ("vision", "motor", "both")] == [False, True, False]
    assert per.replace(window=7).window == 7 and config.extensions.proposals is True  # copies, not in place
    with pytest.raises(TypeError):
        config.replace(windows=3)

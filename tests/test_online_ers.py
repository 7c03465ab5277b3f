"""Tests of the streaming ERS and entrainment (pvmdnn.online_ers) against the batch runs, and of the time budget."""

from __future__ import annotations

import copy
import itertools
import math

import pytest
import torch
from test_ers import LENGTH, N_SEQ, trained  # noqa: F401  (trained: the module's fixture)

from pvmdnn import OnlineEntrainment, OnlineERS
from pvmdnn.ers import ErrorRegression, ERSConfig, StateSubspace, entrain

torch.set_num_threads(1)

OPTIONS = {
    "plain": {},
    "keep_moments": {"keep_moments": True},
    "layers": {
        "layers": {"vision": ("VF", "VM", "VS", "PS"), "motor": ("VS", "PF", "PM", "PS")},
        "start_layers": {"motor": ("PF", "PM", "PS")},
        "unoptimised_start": {"vision": "neutral"},
    },
    "subspace": {"subspace": {"VS": 3, "PS": 2}, "subspace_prior": 1.0},
    "intentions_proposals": {"start_intentions": True, "proposals": True, "keep_moments": True},
    "observation": {"unobserved_first_input": "observation", "window_start_activation": "tanh"},
}


@pytest.fixture(scope="module")
def double(trained):  # noqa: F811
    net, vision, motor = trained
    net = copy.deepcopy(net).double()
    v, m = vision.double(), motor.double()
    return net, v, m, StateSubspace.from_network(net, v, m, {"VS": 3, "PS": 2}, keep_runs=True)


def stream(online, vision: torch.Tensor, motor: torch.Tensor, modality: str, steps: int, every: bool = False):
    """Feed (B, T, ...) sequences step by step: both modalities at t = 0, then the observed one(s) only."""
    online.reset(vision.shape[0])
    out = []
    for t in range(steps):
        first = t == 0 or every
        v = vision[:, t] if first or modality in ("vision", "both") else None
        m = motor[:, t] if first or modality in ("motor", "both") else None
        out.append(online.step(vision=v, motor=m))
    return out


@pytest.mark.parametrize("modality,option", list(itertools.product(("vision", "motor", "both"), OPTIONS)))
def test_online_ers_gives_the_batch_runs_predictions(double, modality, option):
    net, vision, motor, sub = double
    config = ERSConfig.from_mapping(dict(window=3, iterations=4, lr=0.1, **OPTIONS[option]))
    steps = LENGTH  # W = 3: the window slides six times
    batch = ErrorRegression(net, config, sub).run(vision[:2], motor[:2], steps=steps, modality=modality, record="all")
    every = config.unobserved_first_input == "observation"
    online = stream(OnlineERS(net, config, modality, sub), vision[:2], motor[:2], modality, steps, every)
    for t, o in enumerate(online):
        torch.testing.assert_close(o.vision, batch.vision[:, t], rtol=0, atol=1e-10)
        torch.testing.assert_close(o.motor, batch.motor[:, t], rtol=0, atol=1e-10)
        for k, x in batch.activations.items():
            torch.testing.assert_close(o.activations[k], x[:, t], rtol=0, atol=1e-10)
        assert set(o.internal) == set(batch.activations)
        assert o.iterations == (0 if t == 0 else config.iterations)
        assert o.element_iterations.tolist() == batch.iterations[:, t].tolist()
        if t > 0:
            torch.testing.assert_close(o.window_error, batch.window_error[:, t], rtol=0, atol=1e-9)
    if option == "intentions_proposals" and modality == "motor":
        assert bool(batch.proposal_accepted.any())  # the option did something the stream had to follow


def test_online_ers_in_float32_and_its_internal_states(trained):  # noqa: F811
    net, vision, motor = trained
    config = ERSConfig(window=3, iterations=3, lr=0.1)
    batch = ErrorRegression(net, config).run(vision[:1], motor[:1], steps=7, modality="vision", record="all")
    online = stream(OnlineERS(net, config, "vision"), vision[:1], motor[:1], "vision", 7)
    for t, o in enumerate(online):
        torch.testing.assert_close(o.vision, batch.vision[:, t], rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(o.motor, batch.motor[:, t], rtol=1e-5, atol=1e-5)
        # u and v of a context layer: v = 1.7159 tanh(2u/3) (the activations are those of u)
        torch.testing.assert_close(o.activations["PS"], 1.7159 * torch.tanh(2.0 * o.internal["PS"] / 3.0))
    assert online[0].window_error is None and online[0].iterations == 0


def test_the_unobserved_modality_is_never_read_after_frame_0(trained):  # noqa: F811
    net, vision, motor = trained
    online = OnlineERS(net, ERSConfig(window=3, iterations=2), "vision")
    plain = stream(online, vision[:1], motor[:1], "vision", 6)
    online.reset()
    poisoned = [online.step(vision=vision[:1, 0], motor=motor[:1, 0])]
    for t in range(1, 6):
        poisoned.append(online.step(vision=vision[:1, t], motor=torch.full_like(motor[:1, t], math.nan)))
    for a, b in zip(plain, poisoned):
        assert torch.equal(a.vision, b.vision) and torch.equal(a.motor, b.motor)


def test_reset_starts_a_new_sequence(trained):  # noqa: F811
    net, vision, motor = trained
    online = OnlineERS(net, ERSConfig(window=2, iterations=2, extensions={"keep_moments": True}), "motor")
    first = stream(online, vision[1:2], motor[1:2], "motor", 5)
    again = stream(online, vision[1:2], motor[1:2], "motor", 5)  # stream() resets
    for a, b in zip(first, again):
        assert torch.equal(a.vision, b.vision) and torch.equal(a.motor, b.motor)


def test_bad_observations_get_clear_errors(trained):  # noqa: F811
    net, vision, motor = trained
    online = OnlineERS(net, ERSConfig(window=2, iterations=1), "vision")
    online.reset(batch_size=1)
    with pytest.raises(ValueError, match="t = 0 needs both modalities"):
        online.step(vision=vision[:1, 0])
    with pytest.raises(ValueError, match=r"vision must be \(1, 12, 16\)"):
        online.step(vision=vision[:2, 0], motor=motor[:1, 0])
    online.step(vision=vision[:1, 0], motor=motor[:1, 0])
    with pytest.raises(ValueError, match="needs vision"):
        online.step(motor=motor[:1, 1])
    with pytest.raises(ValueError, match="modality"):
        OnlineERS(net, ERSConfig(), "touch")
    with pytest.raises(ValueError, match="extensions.budget_ms"):
        OnlineERS(net, ERSConfig(), "vision", budget_ms=0.0)
    with pytest.raises(ValueError, match="StateSubspace.from_network"):  # an option whose inputs are missing
        OnlineERS(net, ERSConfig(extensions={"motor": {"subspace": {"VS": 2}}}), "motor")
    with torch.inference_mode(), pytest.raises(RuntimeError, match="inference_mode=False"):
        online.step(vision=vision[:1, 1])
    with pytest.raises(ValueError, match="batch_size"):
        online.reset(batch_size=0)


@pytest.mark.parametrize("modality", ["vision", "motor"])
def test_online_entrainment_gives_entrains_predictions(trained, modality):  # noqa: F811
    net, vision, motor = trained
    net = copy.deepcopy(net).double()
    v, m = vision.double(), motor.double()
    batch = entrain(net, v, m, modality, record="all")
    online = stream(OnlineEntrainment(net, modality), v, m, modality, LENGTH)
    for t, o in enumerate(online):
        torch.testing.assert_close(o.vision, batch.vision[:, t], rtol=0, atol=1e-12)
        torch.testing.assert_close(o.motor, batch.motor[:, t], rtol=0, atol=1e-12)
        for k, x in batch.activations.items():
            torch.testing.assert_close(o.activations[k], x[:, t], rtol=0, atol=1e-12)
        assert o.iterations == 0
    with pytest.raises(ValueError, match="entrainment modality"):
        OnlineEntrainment(net, "both")


class FakeClock:
    """Seconds that advance by ``dt`` at every reading (a power of 2 keeps the readings exact)."""

    def __init__(self, dt: float) -> None:
        self.dt, self.calls = dt, 0

    def __call__(self) -> float:
        self.calls += 1
        return self.calls * self.dt


DT_MS = 1000.0 / 256  # 3.90625 ms a reading


# k updates have taken (k + 1) readings after the step's start (one before the first update, one after each), and
# the slowest took one reading: update k + 1 runs only if (k + 2) readings fit the budget.
@pytest.mark.parametrize(
    "budget_ms,expected", [(11.0, 1), (3 * DT_MS, 2), (12.0, 2), (4 * DT_MS, 3), (1.0, 1), (DT_MS, 1), (1e6, 20)]
)
def test_the_budget_is_a_deadline_no_update_that_would_overrun_it_runs(trained, budget_ms, expected):  # noqa: F811
    """The updates stop before the one that the slowest so far says would overrun the budget (the first
    always runs, at most ``iterations``)."""
    net, vision, motor = trained
    config = ERSConfig(window=3, iterations=20, lr=0.1)
    clock = FakeClock(DT_MS / 1000.0)
    online = OnlineERS(net, config, "vision", budget_ms=budget_ms, clock=clock)
    out = stream(online, vision[:2], motor[:2], "vision", 6)
    assert [o.iterations for o in out] == [0] + [expected] * 5
    assert all(o.element_iterations.tolist() == [o.iterations] * 2 for o in out)
    # the optimisation keeps to the budget (but for its first update); the step adds its start and its prediction
    assert all(o.elapsed_ms <= max(budget_ms, 2 * DT_MS) + 2 * DT_MS for o in out[1:])
    # The batch run takes the same budget (ERSConfig.budget_ms) and clock, and stops the same way.
    res = ErrorRegression(net, online.config, clock=FakeClock(DT_MS / 1000.0)).run(vision[:2], motor[:2], steps=6)
    assert res.iterations.tolist() == [[0] + [expected] * 5] * 2
    torch.testing.assert_close(res.vision[:, -1], out[-1].vision, rtol=1e-5, atol=1e-5)


def test_no_budget_is_the_plain_ers(trained):  # noqa: F811
    net, vision, motor = trained
    config = ERSConfig(window=3, iterations=5, lr=0.1)
    clock = FakeClock(1.0)  # a second per reading: any budget would be spent at once
    out = stream(OnlineERS(net, config, "motor", clock=clock), vision[:1], motor[:1], "motor", 5)
    assert [o.iterations for o in out] == [0, 5, 5, 5, 5]
    plain = ErrorRegression(net, config).run(vision[:1], motor[:1], steps=5, modality="motor")
    torch.testing.assert_close(out[-1].motor, plain.motor[:, -1], rtol=1e-5, atol=1e-5)
    assert plain.iterations.tolist() == [[0, 5, 5, 5, 5]]

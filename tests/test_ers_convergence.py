"""Tests of convergence-aware ERS (ers.stop_error, stop_improvement, stop_patience) and of ElementAdam."""

from __future__ import annotations

import copy
import json

import pytest
import torch
from conftest import TINY_IMAGE, load_script, smooth_sequences, tiny_args, tiny_network
from test_ers import LENGTH, trained  # noqa: F401  (trained: the module's fixture)

from pvmdnn.codec import SoftmaxCodec
from pvmdnn.ers import ElementAdam, ErrorRegression, ERSConfig, StateSubspace
from pvmdnn.evaluation import CONDITIONS, ERS_METRICS, experiment2_scores

torch.set_num_threads(1)

FIELDS = ("vision", "motor", "window_error", "window_error_initial", "iterations")


def assert_same(a, b, exact: bool = True, atol: float = 1e-10) -> None:
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        if exact:
            assert torch.equal(x, y), name
        else:
            torch.testing.assert_close(x, y, rtol=0, atol=atol, msg=name)
    for k, x in a.final_window_initial.items():
        if exact:
            assert torch.equal(x, b.final_window_initial[k]), k
        else:
            torch.testing.assert_close(x, b.final_window_initial[k], rtol=0, atol=atol)


@pytest.fixture(scope="module")
def double(trained):  # noqa: F811
    net, vision, motor = trained
    return copy.deepcopy(net).double(), vision.double(), motor.double()


@pytest.fixture(scope="module")
def easy(double):
    """Observations the network predicts itself: its closed loop from the neutral start ERS begins with."""
    net, vision, motor = double
    with torch.no_grad():
        r = net.rollout(net.neutral_initial_internal(1), LENGTH - 1, "closed", vision[:1], motor[:1])
    v = torch.cat([vision[:1, :1], r.vision], 1)  # frame 0, then the predictions of frames 1..T-1
    m = torch.cat([motor[:1, :1], r.motor], 1)
    return v, m


# ------------------------------------------------------------------ the criterion off: the fixed-iteration ERS
@pytest.mark.parametrize("keep_moments", [False, True])
def test_a_criterion_that_never_fires_gives_the_fixed_iteration_result_exactly(trained, keep_moments):  # noqa: F811
    """Threshold 0 and no relative test is the plain ERS; a threshold no window reaches runs the per-element
    machinery (ElementAdam, the per-element tests) and still gives the fixed-iteration result bit for bit."""
    net, vision, motor = trained  # float32: exactness, not a tolerance
    sub = StateSubspace.from_network(net, vision, motor, {"VS": 3})
    base = dict(window=3, iterations=4, lr=0.1, keep_moments=keep_moments, subspace={"motor": {"VS": 3}})
    base["start_intentions"] = {"motor": True}  # both extra kinds of leaves: z and the intention logits
    modality = ["vision", "motor", "both"]
    fixed = ErrorRegression(net, ERSConfig.from_mapping(base), sub).run(vision, motor, modality=modality)
    off = ERSConfig.from_mapping(dict(**base, stop_error=0.0, stop_improvement=0.0))
    assert not off.stops_early
    assert_same(ErrorRegression(net, off, sub).run(vision, motor, modality=modality), fixed)
    never = ERSConfig.from_mapping(dict(**base, stop_error=1e-300))
    assert never.stops_early
    res = ErrorRegression(net, never, sub).run(vision, motor, modality=modality)
    assert_same(res, fixed)
    assert res.iterations[:, 1:].eq(4).all() and res.iterations[:, 0].eq(0).all()


def test_element_adam_is_torch_adam_where_every_element_steps():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(3, 4, 5, generator=g, requires_grad=True)
    y = x.detach().clone().requires_grad_(True)
    ours, theirs = ElementAdam([x], 0.1, (0.9, 0.999)), torch.optim.Adam([y], lr=0.1, betas=(0.9, 0.999))
    for _ in range(7):
        target = torch.randn(3, 4, 5, generator=g)
        for p, opt in ((x, ours), (y, theirs)):
            opt.zero_grad()
            (p - target).pow(2).sum().backward()
            opt.step()
        assert torch.equal(x, y)


def test_element_adam_freezes_an_element_and_lets_it_go_on_as_if_alone():
    g = torch.Generator().manual_seed(1)
    x = torch.randn(2, 6, generator=g, dtype=torch.float64, requires_grad=True)
    alone = x.detach()[1:].clone().requires_grad_(True)
    batched, single = ElementAdam([x], 0.05, (0.9, 0.999)), ElementAdam([alone], 0.05, (0.9, 0.999))
    frozen_at = None
    for i in range(8):
        target = torch.randn(2, 6, generator=g, dtype=torch.float64)
        active = torch.tensor([True, i not in (2, 3, 4)])  # element 1 sits out three updates
        batched.zero_grad()
        (x - target).pow(2).sum().backward()
        before = x.detach().clone()
        batched.step(active)
        if not active[1]:
            frozen_at = i
            assert torch.equal(x.detach()[1], before[1])  # frozen: not moved
            continue
        single.zero_grad()
        (alone - target[1:]).pow(2).sum().backward()
        single.step()
        torch.testing.assert_close(x.detach()[1:], alone.detach(), rtol=0, atol=1e-15)  # its own step count
    assert frozen_at == 4
    assert batched.state[0]["step"].tolist() == [8.0, 5.0]


# ------------------------------------------------------------------ stopping early
def test_an_easy_window_stops_after_one_update(double, easy):
    """Observing its own predictions, the warm start explains the window already: E^(1) ~ 0 < threshold.

    (A small lr: Adam's first steps are about lr per unit however small the gradient, and at lr 0.1 such
    a step makes any window hard.)
    """
    net, vision, motor = double
    v, m = easy
    for modality in ("vision", "motor", "both"):
        config = ERSConfig.from_mapping(dict(window=3, iterations=10, lr=1e-6, modality=modality, stop_error=1e-8))
        res = ErrorRegression(net, config).run(v, m)
        assert res.iterations[0, 0] == 0 and res.iterations[0, 1:].eq(1).all(), modality
        hard = ErrorRegression(net, config).run(vision[1:2], motor[1:2])
        assert hard.iterations[0, 1:].eq(10).all()  # a real sequence stays far above the threshold
        # The relative test alone is tested only from update k = 3 on.
        relative = config.replace(stop_error=0.0, stop_improvement=0.01, stop_patience=3)
        assert (ErrorRegression(net, relative).run(v, m).iterations[0, 1:] >= 3).all(), modality


@pytest.mark.parametrize("tol,k", [(0.05, 1), (0.1, 3), (0.02, 2)])
def test_the_relative_test_stops_at_the_first_update_that_improved_too_little(double, tol, k):
    """The first window (t = 1, from the neutral start): E^(i) of its updates one by one, and the update
    count the criterion E^(i-k) - E^(i) <= tol E^(i-k) gives, against the run's."""
    net, vision, motor = double
    config = ERSConfig(
        window=3, iterations=30, lr=0.1, modality="motor", extensions={"stop_improvement": tol, "stop_patience": k}
    )
    res = ErrorRegression(net, config).run(vision[1:2], motor[1:2], steps=2)
    one = ErrorRegression(net, config.replace(iterations=1, stop_improvement=0.0))
    params = {x: u.requires_grad_(True) for x, u in net.neutral_initial_internal(1).items()}
    opt = torch.optim.Adam(list(params.values()), lr=0.1)
    w = one.modality_weights("motor", 1, vision)
    errors = []
    with torch.enable_grad():
        for _ in range(30):
            before, _ = one.optimise_window(
                params, opt, 0, vision[1:2, :1], motor[1:2, :1], vision[1:2, 1:2] * 0, motor[1:2, 1:2], w
            )
            errors.append(float(before[0]))
    want = next((i for i in range(k, 30) if errors[i - k] - errors[i] <= tol * errors[i - k]), 30)
    assert int(res.iterations[0, 1]) == want
    assert 1 < want < 30  # the test has something to tell


def test_the_threshold_is_on_the_window_error_per_step(double):
    net, vision, motor = double
    config = ERSConfig(window=3, iterations=30, lr=0.1, modality="motor")
    fixed = ErrorRegression(net, config).run(vision[:1], motor[:1], steps=6)
    per_step = fixed.window_error[0, 1:] / torch.tensor([1.0, 2.0, 3.0, 3.0, 3.0], dtype=torch.float64)
    threshold = float(per_step.median())  # some windows reach it after 30 updates, some not
    res = ErrorRegression(net, config.replace(stop_error=threshold)).run(vision[:1], motor[:1], steps=6)
    stopped = res.iterations[0, 1:] < 30
    assert bool(stopped.any()) and not bool(stopped.all())
    n = torch.tensor([1.0, 2.0, 3.0, 3.0, 3.0], dtype=torch.float64)
    assert (res.window_error[0, 1:][stopped] / n[stopped] < threshold).all()  # stopped below the threshold
    assert (res.iterations[0, 1:] >= 1).all()


def test_at_least_one_update_always_runs(double):
    """A threshold every window meets at once stops after the first update: the one-iteration ERS."""
    net, vision, motor = double
    for keep_moments in (False, True):
        base = dict(window=3, lr=0.1, keep_moments=keep_moments)
        res = ErrorRegression(net, ERSConfig.from_mapping(dict(**base, iterations=8, stop_error=1e9))).run(
            vision, motor
        )
        assert res.iterations[:, 0].eq(0).all() and res.iterations[:, 1:].eq(1).all()
        one = ErrorRegression(net, ERSConfig.from_mapping(dict(**base, iterations=1))).run(vision, motor)
        assert_same(res, one)


@pytest.mark.parametrize("keep_moments", [False, True])
def test_freezing_leaves_every_element_as_if_run_alone(double, easy, keep_moments):
    """In one batch elements stop at different updates (frozen, dropped from the rollouts); each ends as alone.

    With ``keep_moments`` an element frozen for a while goes on with its own Adam step count.
    """
    net, vision, motor = double
    config = ERSConfig(
        window=3,
        iterations=12,
        lr=0.1,
        extensions={
            "keep_moments": keep_moments,
            "stop_patience": 2,
            "vision": {"stop_error": 2.0, "stop_improvement": 0.01},
            "motor": {"stop_error": 0.04, "stop_improvement": 0.02},
            "both": {"stop_error": 2.5},
        },
    )
    modality = ["vision", "motor", "vision", "both"]
    v, m = vision[[0, 1, 2, 0]], motor[[0, 1, 2, 0]]
    ers = ErrorRegression(net, config)
    batch = ers.run(v, m, modality=modality, record="all")
    counts = batch.iterations[:, 1:]
    assert (counts >= 1).all() and (counts <= 12).all()
    assert (counts > 1).any() and (counts < 12).any()
    assert len({tuple(c) for c in counts.tolist()}) == 4  # every element stops at its own updates
    assert (counts.min(0).values < counts.max(0).values).all()  # at every step some are frozen before others
    for i in range(4):
        alone = ers.run(v[i : i + 1], m[i : i + 1], modality=modality[i], record="all")
        assert_same(batch.select(slice(i, i + 1)), alone, exact=False)
        for k, x in alone.activations.items():
            torch.testing.assert_close(batch.activations[k][i : i + 1], x, rtol=0, atol=1e-10)


def test_stopping_needs_an_element_adam(double):
    net, vision, motor = double
    ers = ErrorRegression(net, ERSConfig(window=3, iterations=3, extensions={"stop_error": 0.1}))
    params = {k: x.requires_grad_(True) for k, x in net.neutral_initial_internal(1).items()}
    assert isinstance(ers.make_optimizer(list(params.values())), ElementAdam)
    w = ers.modality_weights("vision", 1, vision)
    with pytest.raises(TypeError, match="ElementAdam"):
        ers.optimise_window(
            params,
            torch.optim.Adam(list(params.values())),
            0,
            vision[:1, :1],
            motor[:1, :1],
            vision[:1, 1:3],
            motor[:1, 1:3] * 0,
            w,
        )


@pytest.mark.parametrize(
    "kwargs,key",
    [
        ({"stop_error": -1.0}, "extensions.stop_error"),
        ({"stop_error": {"touch": 1.0}}, "extensions.stop_error"),
        ({"stop_error": {"motor": float("nan")}}, "extensions.motor.stop_error"),
        ({"stop_improvement": -0.1}, "extensions.stop_improvement"),
        ({"stop_improvement": "small"}, "extensions.stop_improvement"),
        ({"stop_patience": 0}, "extensions.stop_patience"),
        ({"stop_patience": 1.5}, "extensions.stop_patience"),
        ({"budget_ms": 0.0}, "extensions.budget_ms"),
        ({"budget_ms": -5.0}, "extensions.budget_ms"),
    ],
)
def test_config_validation(kwargs, key):
    with pytest.raises(ValueError, match=key):
        ERSConfig.from_mapping(kwargs)


def test_per_modality_values():
    config = ERSConfig(extensions={"stop_improvement": 0.1, "motor": {"stop_error": 0.5}})
    assert config.stop_error_for("motor") == 0.5 and config.stop_error_for("vision") == 0.0
    assert config.stop_improvement_for("both") == 0.1 and config.stops_early
    assert not ERSConfig().stops_early and ERSConfig().budget_ms is None


# ------------------------------------------------------------------ Experiment 2's extra metric
def test_experiment2_reports_the_mean_iterations_of_the_ers_conditions():
    net, codec = tiny_network().double(), SoftmaxCodec()
    vision, motor, joints = smooth_sequences(2, 8, TINY_IMAGE)
    batch = {
        "vision": torch.from_numpy(vision).double(),
        "motor": torch.from_numpy(motor).double(),
        "joints": torch.from_numpy(joints).double(),
        "labels": torch.zeros(2, 8, dtype=torch.long),
    }
    fixed, _ = experiment2_scores(net, codec, batch, ERSConfig(window=2, iterations=3), None, steps=6)
    for condition in CONDITIONS:  # without a recognition reference recognition is not scored
        assert {"vision_mse", "joint_rmse_deg"} <= set(fixed[condition])
        assert not {"recognition_acc", "gesture_type_acc"} & set(fixed[condition])
        ers = CONDITIONS[condition][0] == "ers"
        assert (set(ERS_METRICS) <= set(fixed[condition])) == ers
    assert fixed["ers_vision"]["ers_iterations"] == 3.0
    config = ERSConfig(window=2, iterations=6, extensions={"stop_improvement": 0.5, "stop_patience": 1})
    scores, results = experiment2_scores(net, codec, batch, config, None, steps=6)
    for condition in ("ers_vision", "ers_motor"):
        mean = float(results[condition].iterations[:, 1:].double().mean())
        assert scores[condition]["ers_iterations"] == pytest.approx(mean)
        assert 1.0 <= mean < 6.0


def test_the_convergence_script_compares_the_criteria_on_a_trained_run(tmp_path, tiny_data_dir, capsys):
    cli = load_script("fit").main(
        tiny_args(tmp_path, tiny_data_dir, "--trainer.max_epochs", "2", "--test_after_fit", "false")
    )
    out = tmp_path / "conv.json"
    result = load_script("ers_convergence").main(
        [
            "--run",
            cli.trainer.logger.log_dir,
            "--ckpt",
            "last",
            "--window",
            "3",
            "--iterations",
            "4",
            "--steps",
            "8",
            "--stop_improvement",
            "0.5",
            "--stop_error",
            "1e9",
            "--repeats",
            "2",
            "--data.init_args.data_dir",
            str(tiny_data_dir),
            "--out",
            str(out),
        ]
    )
    rows = {(r["criterion"], r["keep_moments"]): r["scores"] for r in result["rows"]}
    for r in result["rows"]:  # --repeats 2: each setting timed twice, the median reported
        assert len(r["times"]) == 2 and min(r["times"]) <= r["seconds"] <= max(r["times"])
    assert set(rows) == {(c, k) for c in ("fixed", "improvement 0.5", "error 1e+09") for k in (False, True)}
    for keep in (False, True):
        assert rows[("fixed", keep)]["ers_vision"]["ers_iterations"] == 4.0
        assert rows[("error 1e+09", keep)]["ers_motor"]["ers_iterations"] == 1.0  # at least one update
        assert 1.0 <= rows[("improvement 0.5", keep)]["ers_vision"]["ers_iterations"] <= 4.0
    assert json.loads(out.read_text())["iterations"] == 4
    assert "improvement 0.5" in capsys.readouterr().out

"""MuJoCo imitation scene, the 16 primitives and the ERS test sequences (short, simulated once)."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from datamodules.sequences import load_sequences  # noqa: E402
from datamodules.simulation.primitives import (  # noqa: E402
    GESTURES,
    PRIMITIVES,
    Primitive,
    PrimitiveConfig,
    ers_segment_order,
    get_simulator,
    map_arms,
    primitive_names,
    primitive_targets,
    simulate_dataset,
    simulate_test,
    simulate_training,
    time_warp,
)

NAMES = ["L-full-half", "L-full-none", "R-none-full", "B-full-full"]
SMALL = dict(
    length=16,
    cycles=1.5,
    onset=1,
    rest=4,
    ramp=2,
    delay=3,
    control_dt=0.1,
    primitives=NAMES,
    num_test_sequences=2,
    test_segments=2,
    noise_std=3.0,
    time_jitter=0.5,
    test_seeds=[3],
)
HOME = 60.0


def small_config(**kw) -> PrimitiveConfig:
    return PrimitiveConfig(**{**SMALL, **kw})


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    paths = simulate_dataset(small_config(), out)
    return load_sequences(paths["train"]), load_sequences(paths["test"]), paths


def _row(train, name: str) -> int:
    return train.names.index(name)


def _onset(angles: np.ndarray, tol: float = 2.0) -> int:
    """First step at which an angle trace leaves home by more than ``tol`` degrees."""
    moved = np.flatnonzero(np.abs(angles - HOME) > tol)
    return int(moved[0]) if moved.size else len(angles)


# ------------------------------------------------------------------ primitives
def test_sixteen_primitives():
    names = primitive_names()
    assert len(names) == len(set(names)) == 16
    gestures = [Primitive.parse(n).gesture for n in names]
    assert [gestures.count(g) for g in GESTURES] == [6, 6, 4]
    for n in names:
        p = Primitive.parse(n)
        first = {"left": [0], "right": [1], "both": [0, 1]}[p.gesture]
        assert all(p.levels[a] != "none" for a in first)
    with pytest.raises(ValueError, match="unknown primitive"):
        Primitive.parse("L-none-full")  # the first arm cannot stay still


def test_planned_trajectories_default_config():
    cfg = PrimitiveConfig()
    plans = np.stack([primitive_targets(n, cfg) for n in PRIMITIVES])
    assert plans.shape == (16, 81, 2)
    np.testing.assert_allclose(plans[:, 0], HOME)
    np.testing.assert_allclose(plans[:, -cfg.rest :], HOME, atol=1e-9)
    assert plans.min() >= 0 and plans.max() <= 120
    assert len({p.tobytes() for p in plans}) == 16
    for name, plan in zip(PRIMITIVES, plans):
        p = Primitive.parse(name)
        on = [_onset(plan[:, a], tol=0.5) for a in (0, 1)]
        if p.gesture == "left":
            assert on[0] < on[1]
        elif p.gesture == "right":
            assert on[1] < on[0]
        else:
            assert on[0] == on[1]


def test_config_validation_and_key():
    with pytest.raises(ValueError, match="mapping"):
        PrimitiveConfig(mapping="sideways")
    with pytest.raises(ValueError, match="unknown primitive"):
        PrimitiveConfig(primitives=["L-full-full", "X"])
    with pytest.raises(ValueError, match="window"):
        PrimitiveConfig(length=10)
    with pytest.raises(ValueError, match="elbow range"):
        PrimitiveConfig(amplitude_full=70.0)
    assert PrimitiveConfig(home_angle=60).cache_key() == PrimitiveConfig(home_angle=60.0).cache_key()
    assert PrimitiveConfig(val_seed=4).cache_key() != PrimitiveConfig(val_seed=5).cache_key()
    assert PrimitiveConfig(test_seeds=[4]).cache_key() != PrimitiveConfig(test_seeds=[5]).cache_key()


def test_time_warp_and_order():
    rng = np.random.default_rng(0)
    for jitter in (0.0, 2.0, 50.0):
        tau = time_warp(80, jitter, rng)
        assert tau[0] == 0 and tau[-1] == pytest.approx(80)
        assert (np.diff(tau) > 0).all()
    order = ers_segment_order(16, 4, 4, np.random.default_rng(0))
    assert order.shape == (4, 4) and sorted(order.ravel()) == list(range(16))
    order = ers_segment_order(3, 2, 2, np.random.default_rng(0))
    assert order.shape == (2, 2) and set(order.ravel()) <= {0, 1, 2}


# ------------------------------------------------------------------ scene and rendering
def test_renderer_sees_demonstrator_arms_not_own_body():
    sim = get_simulator(small_config())
    scene, render = sim.scene, sim.renderer
    assert scene.model.opt.timestep == pytest.approx(0.002)
    flags = render.renderer.scene.flags
    import mujoco

    assert not flags[mujoco.mjtRndFlag.mjRND_SHADOW] and not flags[mujoco.mjtRndFlag.mjRND_REFLECTION]
    scene.reset(85.0, {"learner": [HOME, HOME], "demo": [HOME, HOME]})
    home = render.render(scene.data)
    assert home.shape == (48, 64) and home.dtype == np.float32
    assert -1 <= home.min() < -0.5 and 0.5 < home.max() <= 1  # dark background, bright arms
    scene.reset(85.0, {"learner": [0.0, 120.0], "demo": [HOME, HOME]})  # own arms out of view
    np.testing.assert_array_equal(render.render(scene.data), home)
    scene.reset(85.0, {"learner": [HOME, HOME], "demo": [HOME, 110.0]})  # demonstrator's right arm
    diff = np.abs(render.render(scene.data) - home)
    assert (diff > 0.5).sum() >= 10
    cols = np.flatnonzero(diff.max(0) > 0.5)
    assert cols.max() < 32  # its right arm is on the left of the image


def test_servos_move_by_physics():
    cfg = small_config()
    sim = get_simulator(cfg)
    sim.scene.reset(cfg.shoulder_angle, {"learner": [HOME, HOME], "demo": [HOME, HOME]})
    sim.scene.set_targets("demo", "elbow", np.array([100.0, 100.0]))
    sim.scene.step(5)
    mid = sim.scene.angles("demo")
    assert (mid > HOME + 0.1).all() and (mid < 99).all()  # on its way, not teleported
    sim.scene.step(500)
    np.testing.assert_allclose(sim.scene.angles("demo"), 100.0, atol=1.0)
    np.testing.assert_allclose(sim.scene.angles("learner"), HOME, atol=0.5)


# ------------------------------------------------------------------ training data
def test_shapes_and_ranges(dataset):
    train, test, paths = dataset
    n, length = len(NAMES), SMALL["length"] + 1
    assert train.vision.shape == (n, length, 48, 64) and train.vision.dtype == np.float32
    assert train.motor.shape == (n, length, 2, 10)
    assert train.joints.shape == (n, length, 2)
    assert train.vision.min() >= -1 and train.vision.max() <= 1
    np.testing.assert_allclose(train.motor.sum(-1), 1.0, atol=1e-5)
    assert (train.motor >= 0).all()
    assert train.joints.min() >= 0 and train.joints.max() <= 120
    assert train.names == NAMES
    assert train.gesture == ["left", "left", "right", "both"]
    np.testing.assert_array_equal(train.idxd, np.arange(n))
    np.testing.assert_allclose(train.extra["amplitudes"], [[50, 25], [50, 0], [0, 50], [50, 50]])
    np.testing.assert_array_equal(train.labels, np.repeat(np.arange(n)[:, None], length, 1))
    from pvmdnn.codec import SoftmaxCodec

    np.testing.assert_allclose(SoftmaxCodec().decode(train.motor), train.joints, atol=1e-2)
    assert paths["train"].with_suffix(".json").is_file()


def test_deterministic(dataset):
    train, test, _ = dataset
    again = simulate_training(small_config())
    for key in ("vision", "motor", "joints"):
        np.testing.assert_array_equal(again[key], getattr(train, key))
    again = simulate_test(small_config())
    for key in ("vision", "motor", "joints", "labels"):
        np.testing.assert_array_equal(again[key], getattr(test, key))
    other = simulate_test(small_config(test_seeds=[4]))
    assert not np.array_equal(other["joints"], test.joints)


def test_primitives_distinct(dataset):
    train, _, _ = dataset
    for i in range(len(NAMES)):
        for j in range(i):
            assert np.abs(train.vision[i] - train.vision[j]).mean() > 0.005, (NAMES[i], NAMES[j])
            assert np.abs(train.joints[i] - train.joints[j]).max() > 5.0, (NAMES[i], NAMES[j])


def test_none_arm_stays_home(dataset):
    train, _, _ = dataset
    left_only, right_only = _row(train, "L-full-none"), _row(train, "R-none-full")
    assert np.ptp(train.joints[left_only, :, 1]) < 1.0
    assert np.ptp(train.joints[left_only, :, 0]) > 40.0
    assert np.ptp(train.joints[right_only, :, 0]) < 1.0
    assert np.ptp(train.joints[right_only, :, 1]) > 40.0
    half = _row(train, "L-full-half")
    assert 0.25 < np.ptp(train.joints[half, :, 1]) / np.ptp(train.joints[half, :, 0]) < 0.75
    np.testing.assert_allclose(train.joints[:, 0], HOME, atol=0.01)  # the home frame


def test_first_arm_differs_by_gesture(dataset):
    train, _, _ = dataset
    onsets = {n: [_onset(train.joints[_row(train, n), :, a]) for a in (0, 1)] for n in NAMES}
    assert onsets["L-full-half"][0] < onsets["L-full-half"][1]
    assert onsets["B-full-full"][0] == onsets["B-full-full"][1]
    assert onsets["R-none-full"][1] < onsets["R-none-full"][0]
    assert onsets["B-full-full"][0] == onsets["L-full-half"][0] == onsets["R-none-full"][1]


def test_learner_lags_demonstrator(dataset):
    train, _, _ = dataset
    mapped = map_arms(train.extra["demo_joints"], "mirror")
    err = [np.mean((train.joints[:, s:] - mapped[:, : mapped.shape[1] - s]) ** 2) for s in range(4)]
    assert int(np.argmin(err)) >= 1  # imitation lags what it sees
    plan = train.extra["targets"]
    assert np.abs(train.joints - plan).max() > 1.0


def test_frames_show_the_moving_arm(dataset):
    train, _, _ = dataset
    for name, side in (("L-full-none", slice(0, 32)), ("R-none-full", slice(32, 64))):
        motion = train.vision[_row(train, name)].std(axis=0)  # (H, W) per-pixel change over time
        other = slice(32, 64) if side.start == 0 else slice(0, 32)
        assert motion[:, side].sum() > 5 * motion[:, other].sum(), name
        assert motion.max() > 0.3
    # anatomical mapping: the learner's left copies the demonstrator's left, on the image's right
    anat = simulate_training(small_config(mapping="anatomical", primitives=["L-full-none"]))
    motion = anat["vision"][0].std(axis=0)
    assert motion[:, 32:].sum() > 5 * motion[:, :32].sum()
    np.testing.assert_allclose(anat["joints"][0], train.joints[_row(train, "L-full-none")], atol=0.5)


# ------------------------------------------------------------------ ERS test data
def test_ers_sequences(dataset):
    train, test, _ = dataset
    seg, n_seg = SMALL["length"], SMALL["test_segments"]
    assert test.vision.shape == (2, 1 + n_seg * seg, 48, 64)
    assert test.labels.shape == (2, 1 + n_seg * seg)
    segments = test.extra["segments"]
    assert segments.shape == (2, n_seg)
    for i in range(2):
        expect = np.r_[segments[i, 0], np.repeat(segments[i], seg)]
        np.testing.assert_array_equal(test.labels[i], expect)
        assert test.names[i] == "+".join(NAMES[p] for p in segments[i])
    gesture_index = np.array([GESTURES.index(g) for g in train.gesture])
    np.testing.assert_array_equal(test.extra["gesture_labels"], gesture_index[test.labels])
    assert len(set(segments.ravel())) == 4  # 2 x 2 segments cover the 4 primitives once
    noise = test.joints - test.extra["joints_clean"]
    assert 2.0 < noise.std() < 4.0
    np.testing.assert_allclose(test.motor.sum(-1), 1.0, atol=1e-5)
    assert test.joints.min() >= 0 and test.joints.max() <= 120
    # each segment starts from home; its clean joints are closest to its own training primitive
    for i in range(2):
        for j, p in enumerate(segments[i]):
            start = 1 + j * seg
            clean = test.extra["joints_clean"][i, start : start + seg]
            assert np.abs(test.extra["joints_clean"][i, start - 1] - HOME).max() < 5.0
            dist = np.abs(clean[None] - train.joints[:, 1:]).mean(axis=(1, 2))
            assert int(np.argmin(dist)) == p

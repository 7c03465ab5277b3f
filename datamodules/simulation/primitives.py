"""The 16 hand-waving primitives, the imitation controller and the ERS test sequences.

Section III.A of the paper: a learner robot imitates the hand-waving gestures of a
demonstrator robot it watches through the camera in its left eye; the data are the
grayscale frames it sees and its own left and right elbow angles.

Naming. A primitive is ``"<G>-<left>-<right>"``: the gesture type ``G`` is the arm
that moves first at onset (``L`` left, ``R`` right, ``B`` both) and ``left`` /
``right`` are the waving amplitudes (``full``, ``half``, ``none``) of the learner's
left and right elbows, the order of the ``joints`` / ``motor`` arrays. With the
default ``mirror`` mapping the learner copies the demonstrator like a mirror image:
its left elbow follows the demonstrator's right elbow, which is on the left of the
image, so "left" means the left of the image as well. With the ``anatomical``
mapping it follows the demonstrator's own left elbow (on the right of the image).

The 16 primitives: left-first, left in {full, half} x right in {full, half, none}
(6); right-first, the mirror (6); both-first, left, right in {full, half} (4). Each
starts in the home posture (shoulders raised sideways, elbows at ``home_angle``),
rests ``onset`` steps, the first arm waves (a sine about the home angle under a
raised-cosine envelope of ``ramp`` steps), the second one starts ``delay`` steps
later (at once for "both"; never for "none"), both settle back to home ``rest``
steps before the end. A sequence has ``length + 1`` frames (the home frame, then
``length`` steps).

Imitation controller. Frame k is rendered and recorded, then the learner sets its
elbow servo targets to the (mapped) demonstrator elbow angles it observes at frame
k and holds them for one control period, while the demonstrator's servo targets
follow its planned trajectory (linearly interpolated between frames). Both robots
move by ``mj_step`` through their PD servos, so the learner's recorded elbow angles
lag the demonstrator by the observation delay plus its servo response.

ERS sequences. Each concatenates ``test_segments`` training primitives through
the home posture, with a smooth random time warp (``time_jitter``, steps) of every
segment's demonstrator trajectory, simulated as one continuous physics run; then
Gaussian noise (``noise_std``, degrees) is added to the learner's recorded joints
before encoding. One *draw* of ``num_test_sequences`` sequences is made per seed: by
default 4 sequences of 4 segments cover all 16 primitives once (a seeded permutation),
and the seed also sets the time warps and the noise. ``labels`` (N, L) give the
primitive index (into the training file's order) of every step, ``gesture_labels``
(N, L) the gesture type index, ``draw`` (N,) the seed of each sequence.

Splits. The training primitives do not depend on any seed. The draw (or draws) of ``val_seed``
is the *validation* split (``val_ers.npz``: ERS settings are chosen on it); the draws
of ``test_seeds`` (other seeds: other orders, warps and noise) are the *test* split
(``test.npz``, the draws concatenated), which is only reported.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from datamodules.sequences import save_sequences
from datamodules.simulation.scene import (
    ELBOW_RANGE_DEG,
    FrameRenderer,
    SceneConfig,
    TwoRobotScene,
    build_scene_xml,
    import_mujoco,
)
from pvmdnn.codec import SoftmaxCodec

GENERATOR_VERSION = 1
GESTURES = ("left", "right", "both")
GESTURE_CODES = {"L": "left", "R": "right", "B": "both"}
LEVELS = ("full", "half", "none")
MAPPINGS = ("mirror", "anatomical")


def primitive_names() -> list[str]:
    """The 16 primitives in their canonical order (the index used by ``labels``)."""
    names = [f"L-{lft}-{rgt}" for lft in ("full", "half") for rgt in LEVELS]
    names += [f"R-{lft}-{rgt}" for rgt in ("full", "half") for lft in LEVELS]
    names += [f"B-{lft}-{rgt}" for lft in ("full", "half") for rgt in ("full", "half")]
    return names


PRIMITIVES = tuple(primitive_names())


@dataclass(frozen=True)
class Primitive:
    """One hand-waving primitive.

    Attributes:
        name: ``"<G>-<left>-<right>"``, e.g. ``"L-full-half"``.
        gesture: The arm that moves first: ``"left"``, ``"right"`` or ``"both"``.
        levels: Waving amplitude level of the learner's (left, right) elbow.
    """

    name: str
    gesture: str
    levels: tuple[str, str]

    @classmethod
    def parse(cls, name: str) -> Primitive:
        """Parse and validate a primitive name.

        Raises:
            ValueError: If the name is not one of :data:`PRIMITIVES`.
        """
        if name not in PRIMITIVES:
            raise ValueError(f"unknown primitive {name!r}; valid names are {list(PRIMITIVES)}")
        code, lft, rgt = name.split("-")
        return cls(name, GESTURE_CODES[code], (lft, rgt))


def _cast(value: Any, type_str: str) -> Any:
    """Normalise a config value to its annotated type (so 60 and 60.0 hash alike)."""
    if value is None:
        return None
    if type_str.startswith("int | list[int]"):  # one seed or several
        return [int(v) for v in value] if isinstance(value, (list, tuple)) else int(value)
    if type_str.startswith("float"):
        return float(value)
    if type_str.startswith("int"):
        return int(value)
    if type_str.startswith("list[int]"):
        return [int(v) for v in value]
    if type_str.startswith("list"):
        return [str(v) for v in value]
    return value


@dataclass
class PrimitiveConfig:
    """Everything that determines the generated data (its hash names the cache folder).

    Attributes:
        length: Steps after the home frame (a sequence has ``length + 1`` frames).
        cycles: Waving cycles of the first arm between onset and the final rest.
        delay: Steps between the onsets of the first and the second arm.
        onset: Steps at home before the first arm starts.
        rest: Steps at home at the end (both arms back by then).
        ramp: Raised-cosine envelope ramp at the start and end of waving (steps).
        home_angle: Elbow angle of the home posture (degrees).
        amplitude_full: Peak elbow excursion from home of "full" waving (degrees).
        amplitude_half: Peak elbow excursion of "half" waving (degrees).
        shoulder_angle: Sideways shoulder abduction held throughout (degrees; 90 = horizontal).
        mapping: ``"mirror"`` (learner's left copies the demonstrator's right) or
            ``"anatomical"`` (left copies left).
        primitives: Subset of primitive names to generate (tests); ``None``: all 16.
        image_height: Frame height H.
        image_width: Frame width W.
        control_dt: Seconds per recorded step (the camera / control period).
        timestep: Physics time step (seconds); ``control_dt`` must be a multiple.
        demo_kp: Demonstrator elbow servo stiffness (N m / rad).
        learner_kp: Learner elbow servo stiffness (N m / rad).
        dampratio: Servo damping relative to critical damping.
        num_test_sequences: ERS sequences per draw, in the validation and in each test draw
            (0: no ERS files).
        test_segments: Primitives concatenated in one ERS sequence.
        noise_std: Std of the Gaussian noise added to the ERS joints (degrees).
        time_jitter: Std of the smooth time warp of each ERS segment (steps).
        val_seed: Seed of the validation draw (permutation, time warps and noise), or a list of seeds
            for several validation draws (concatenated in that order); ``None`` or ``[]``: no
            validation ERS file.
        test_seeds: Seeds of the test draws, none equal to a ``val_seed``; ``[]``: no test file.
        codec_low: Lowest softmax reference angle (degrees).
        codec_high: Highest softmax reference angle (degrees).
        codec_units: Softmax units per joint (S).
        codec_width: Softmax Gaussian width (degrees); ``None``: the reference spacing.
    """

    length: int = 80
    cycles: float = 3.0
    delay: int = 10
    onset: int = 2
    rest: int = 8
    ramp: int = 4
    home_angle: float = 60.0
    amplitude_full: float = 50.0
    amplitude_half: float = 25.0
    shoulder_angle: float = 85.0
    mapping: str = "mirror"
    primitives: list[str] | None = None
    image_height: int = 48
    image_width: int = 64
    control_dt: float = 0.05
    timestep: float = 0.002
    demo_kp: float = 16.0
    learner_kp: float = 8.0
    dampratio: float = 1.3
    num_test_sequences: int = 4
    test_segments: int = 4
    noise_std: float = 2.0
    time_jitter: float = 2.0
    val_seed: int | list[int] | None = 0
    test_seeds: list[int] = dataclasses.field(default_factory=lambda: [1, 2, 3])
    codec_low: float = 0.0
    codec_high: float = 120.0
    codec_units: int = 10
    codec_width: float | None = None

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            setattr(self, f.name, _cast(getattr(self, f.name), str(f.type)))
        self.validate()

    def validate(self) -> None:
        """Check the settings for consistency.

        Raises:
            ValueError: Naming the offending setting.
        """
        if self.mapping not in MAPPINGS:
            raise ValueError(f"mapping must be one of {MAPPINGS}, got {self.mapping!r}")
        if self.primitives is not None:
            if not self.primitives:
                raise ValueError("primitives must be null (all 16) or a non-empty list of names")
            for name in self.primitives:
                Primitive.parse(name)
            if len(set(self.primitives)) != len(self.primitives):
                raise ValueError(f"primitives contains duplicates: {self.primitives}")
        for key in ("onset", "rest", "ramp", "delay"):
            if getattr(self, key) < 0:
                raise ValueError(f"{key} must be >= 0, got {getattr(self, key)}")
        window = self.length - self.rest - self.onset
        if window < 2 * max(self.ramp, 1) or self.delay >= window - 2 * self.ramp:
            raise ValueError(
                f"length ({self.length}) leaves a waving window of {window} steps after onset "
                f"({self.onset}) and rest ({self.rest}); it must exceed 2 * ramp ({self.ramp}) + "
                f"delay ({self.delay})"
            )
        if self.cycles <= 0:
            raise ValueError(f"cycles must be > 0, got {self.cycles}")
        lo, hi = ELBOW_RANGE_DEG
        for amp in ("amplitude_full", "amplitude_half"):
            a = getattr(self, amp)
            if a < 0 or self.home_angle - a < lo or self.home_angle + a > hi:
                raise ValueError(
                    f"home_angle ({self.home_angle}) +- {amp} ({a}) must stay within the elbow range {lo}-{hi}"
                )
        if self.image_height < 8 or self.image_width < 8:
            raise ValueError(f"image size must be at least 8x8, got {self.image_height}x{self.image_width}")
        if self.timestep <= 0 or self.control_dt < self.timestep:
            raise ValueError(f"need 0 < timestep ({self.timestep}) <= control_dt ({self.control_dt})")
        if abs(self.control_dt / self.timestep - round(self.control_dt / self.timestep)) > 1e-6:
            raise ValueError(f"control_dt ({self.control_dt}) must be a multiple of timestep ({self.timestep})")
        if self.num_test_sequences < 0 or self.test_segments < 1:
            raise ValueError(
                f"need num_test_sequences >= 0 and test_segments >= 1, got {self.num_test_sequences}, "
                f"{self.test_segments}"
            )
        if any(x < 0 for x in self.ers_seeds):
            raise ValueError(f"val_seed and test_seeds must be >= 0, got {self.val_seed} and {self.test_seeds}")
        for key, values in (("val_seed", self.val_seeds), ("test_seeds", list(self.test_seeds))):
            if len(set(values)) != len(values):
                raise ValueError(f"{key} contains duplicates: {values}")
        shared = sorted(set(self.val_seeds) & set(self.test_seeds))
        if shared:
            raise ValueError(
                f"test_seeds {self.test_seeds} contains val_seed {shared}: the test draws must be "
                "sequences the validation never saw"
            )
        if self.noise_std < 0 or self.time_jitter < 0:
            raise ValueError(f"noise_std and time_jitter must be >= 0, got {self.noise_std}, {self.time_jitter}")
        SoftmaxCodec(self.codec_low, self.codec_high, self.codec_units, self.codec_width)

    # ------------------------------------------------------------------ derived
    @property
    def val_seeds(self) -> list[int]:
        """The seeds of the validation draws, in file order (``[]``: no validation split)."""
        if self.val_seed is None:
            return []
        return list(self.val_seed) if isinstance(self.val_seed, list) else [self.val_seed]

    @property
    def ers_seeds(self) -> list[int]:
        """The seeds of every ERS draw: the validation draws, then the test draws."""
        return self.val_seeds + list(self.test_seeds)

    @property
    def names(self) -> list[str]:
        """Names of the generated training primitives, in file order."""
        return list(self.primitives) if self.primitives is not None else list(PRIMITIVES)

    @property
    def substeps(self) -> int:
        """Physics steps per recorded step."""
        return int(round(self.control_dt / self.timestep))

    @property
    def codec(self) -> SoftmaxCodec:
        """The softmax codec of the motor arrays."""
        return SoftmaxCodec(self.codec_low, self.codec_high, self.codec_units, self.codec_width)

    def scene_config(self) -> SceneConfig:
        """The scene settings these generator settings imply."""
        return SceneConfig(
            image_height=self.image_height,
            image_width=self.image_width,
            timestep=self.timestep,
            demo_kp=self.demo_kp,
            learner_kp=self.learner_kp,
            dampratio=self.dampratio,
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON dictionary of the settings."""
        return dataclasses.asdict(self)

    def cache_key(self) -> str:
        """Hash of the settings, the generator version and the scene MJCF (12 hex digits)."""
        blob = json.dumps(
            {
                "version": GENERATOR_VERSION,
                "config": self.to_dict(),
                "scene": build_scene_xml(self.scene_config()),
            },
            sort_keys=True,
        )
        return hashlib.sha1(blob.encode()).hexdigest()[:12]


# ---------------------------------------------------------------------- trajectories
def wave(
    t: np.ndarray, start: float, end: float, amplitude: float, period: float, ramp: float, home: float
) -> np.ndarray:
    """Elbow angle of one arm: a sine about ``home`` under a raised-cosine envelope.

    Args:
        t: Times in steps (may be fractional, e.g. time-warped).
        start: Step at which waving starts.
        end: Step by which the arm is back at home.
        amplitude: Peak excursion (degrees); 0 keeps the arm at home.
        period: Waving period (steps).
        ramp: Length of the envelope's rise and fall (steps).
        home: Home angle (degrees).

    Returns:
        Angles (degrees), same shape as ``t``.
    """
    t = np.asarray(t, dtype=np.float64)
    if amplitude == 0 or end <= start:
        return np.full_like(t, home)
    ramp = max(float(ramp), 1e-9)
    rise = np.clip((t - start) / ramp, 0.0, 1.0)
    fall = np.clip((end - t) / ramp, 0.0, 1.0)
    envelope = (0.5 - 0.5 * np.cos(np.pi * rise)) * (0.5 - 0.5 * np.cos(np.pi * fall))
    return home + amplitude * envelope * np.sin(2 * np.pi * (t - start) / period)


def primitive_targets(primitive: Primitive | str, cfg: PrimitiveConfig, t: np.ndarray | None = None) -> np.ndarray:
    """Planned elbow angles of a primitive in the learner's frame.

    Args:
        primitive: The primitive or its name.
        cfg: Generator settings.
        t: Times in steps; defaults to ``0..length`` (``length + 1`` frames).

    Returns:
        (len(t), 2) angles in degrees, ``[left, right]`` of the learner.
    """
    prim = Primitive.parse(primitive) if isinstance(primitive, str) else primitive
    t = np.arange(cfg.length + 1, dtype=np.float64) if t is None else np.asarray(t, dtype=np.float64)
    end = cfg.length - cfg.rest
    period = (end - cfg.onset) / cfg.cycles
    amps = {"full": cfg.amplitude_full, "half": cfg.amplitude_half, "none": 0.0}
    first = {"left": (0,), "right": (1,), "both": (0, 1)}[prim.gesture]
    out = np.empty((t.shape[0], 2))
    for arm in (0, 1):
        start = cfg.onset if arm in first else cfg.onset + cfg.delay
        out[:, arm] = wave(t, start, end, amps[prim.levels[arm]], period, cfg.ramp, cfg.home_angle)
    return out


def amplitudes_of(primitive: Primitive | str, cfg: PrimitiveConfig) -> np.ndarray:
    """Peak elbow excursions (degrees) of the learner's (left, right) arm."""
    prim = Primitive.parse(primitive) if isinstance(primitive, str) else primitive
    amps = {"full": cfg.amplitude_full, "half": cfg.amplitude_half, "none": 0.0}
    return np.array([amps[level] for level in prim.levels], dtype=np.float32)


def map_arms(angles: np.ndarray, mapping: str) -> np.ndarray:
    """Map ``[left, right]`` elbow angles between the two robots (an involution).

    ``mirror`` swaps the arms (learner's left <-> demonstrator's right); ``anatomical``
    keeps them.
    """
    angles = np.asarray(angles)
    return angles[..., ::-1].copy() if mapping == "mirror" else angles.copy()


def time_warp(length: int, jitter: float, rng: np.random.Generator) -> np.ndarray:
    """A smooth, monotone random time warp of ``0..length`` with fixed end points.

    tau(t) = t + z1 sin(pi t / length) + z2 sin(2 pi t / length), z ~ N(0, jitter^2),
    scaled down where needed so that tau stays strictly increasing.

    Returns:
        (length + 1,) warped times in steps.
    """
    t = np.arange(length + 1, dtype=np.float64)
    z = rng.normal(0.0, jitter, size=2) if jitter > 0 else np.zeros(2)
    limit = 0.5 * length / np.pi  # |dtau/dt - 1| <= pi / length * (|z1| + 2 |z2|) <= 0.5
    size = abs(z[0]) + 2 * abs(z[1])
    if size > limit:
        z *= limit / size
    u = t / length
    return t + z[0] * np.sin(np.pi * u) + z[1] * np.sin(2 * np.pi * u)


def ers_segment_order(num_primitives: int, num_sequences: int, segments: int, rng: np.random.Generator) -> np.ndarray:
    """Primitive indices of the test segments: seeded permutations, concatenated as needed.

    With 16 primitives, 4 sequences and 4 segments every primitive appears exactly once.

    Returns:
        (num_sequences, segments) int64 indices.
    """
    need = num_sequences * segments
    order = np.concatenate(
        [rng.permutation(num_primitives) for _ in range(-(-need // num_primitives))] or [np.zeros(0, int)]
    )
    return order[:need].reshape(num_sequences, segments).astype(np.int64)


# ---------------------------------------------------------------------- simulation
class ImitationSimulator:
    """The scene, its renderer and the imitation controller.

    :meth:`run` is the scripted imitation of the training data. The same control loop is
    open for another learner policy (e.g. a network's predicted joints, ``scripts/imitate.py``):
    :meth:`begin` an episode, then per control step k :meth:`observe` frame k and
    :meth:`advance` the physics by one control period with the learner's elbow servo targets.

    Args:
        cfg: Generator settings.
        stage_camera: Build the scene with the third-person stage camera
            (:attr:`~datamodules.simulation.scene.SceneConfig.stage_camera`; the learner's
            frames are the same either way).
    """

    def __init__(self, cfg: PrimitiveConfig, stage_camera: bool = False) -> None:
        self.scene_cfg = dataclasses.replace(cfg.scene_config(), stage_camera=stage_camera)
        self.scene = TwoRobotScene(self.scene_cfg)
        self.renderer = FrameRenderer(self.scene.model, cfg.image_height, cfg.image_width)
        self._demo_plan: np.ndarray | None = None
        self._substeps = cfg.substeps

    def begin(self, plan: np.ndarray, cfg: PrimitiveConfig) -> None:
        """Start an episode: both robots at rest, the demonstrator at its plan's first posture.

        Args:
            plan: (L, 2) planned elbow angles in the learner's frame (degrees); the
                demonstrator executes ``map_arms(plan)``.
            cfg: Generator settings (mapping, home posture, control period).
        """
        self._demo_plan = map_arms(plan, cfg.mapping)
        self._substeps = cfg.substeps
        home = np.full(2, cfg.home_angle)
        self.scene.reset(cfg.shoulder_angle, {"learner": home, "demo": self._demo_plan[0]})

    def observe(self) -> np.ndarray:
        """The learner's current frame, (H, W) float32 in [-1, 1] (the training data's preprocessing)."""
        return self.renderer.render(self.scene.data)

    def advance(self, k: int, learner_targets: np.ndarray) -> None:
        """One control period from step k to k+1, moved by ``mj_step`` through the servos.

        The learner's elbow servos hold ``learner_targets`` ([left, right], degrees) for the
        period, while the demonstrator's targets follow its plan (linearly interpolated from
        posture k to k+1).
        """
        if self._demo_plan is None:
            raise RuntimeError("ImitationSimulator.advance before begin()")
        scene, n_sub = self.scene, self._substeps
        scene.set_targets("learner", "elbow", learner_targets)
        a, b = self._demo_plan[k], self._demo_plan[k + 1]
        for s in range(1, n_sub + 1):
            scene.set_targets("demo", "elbow", a + (b - a) * (s / n_sub))
            scene.step()

    def run(self, plan: np.ndarray, cfg: PrimitiveConfig) -> dict[str, np.ndarray]:
        """Simulate one continuous episode of the scripted imitation.

        Args:
            plan: (L, 2) planned elbow angles in the learner's frame (degrees); the
                demonstrator executes ``map_arms(plan)``, the learner imitates what it sees.
            cfg: Generator settings (mapping, home posture, control period).

        Returns:
            ``vision`` (L, H, W) float32 in [-1, 1], ``joints`` (L, 2) the learner's
            elbow angles, ``demo_joints`` (L, 2) the demonstrator's (its own left,
            right), both float32 degrees.
        """
        scene = self.scene
        length = plan.shape[0]
        vision = np.empty((length, cfg.image_height, cfg.image_width), dtype=np.float32)
        joints = np.empty((length, 2), dtype=np.float32)
        demo = np.empty((length, 2), dtype=np.float32)
        self.begin(plan, cfg)
        for k in range(length):
            vision[k] = self.observe()
            joints[k] = scene.angles("learner")
            demo[k] = scene.angles("demo")
            if k == length - 1:
                break
            # imitation: hold the observed (mapped) demonstrator elbows as own targets
            self.advance(k, scripted_imitation(demo[k], cfg))
        return {"vision": vision, "joints": joints, "demo_joints": demo}

    def close(self) -> None:
        """Free the renderer's GL context."""
        self.renderer.close()


def scripted_imitation(demo_deg: np.ndarray, cfg: PrimitiveConfig) -> np.ndarray:
    """The scripted learner's elbow servo targets: the observed demonstrator elbows, mapped to its own arms."""
    return map_arms(demo_deg, cfg.mapping)


_SIMULATOR: ImitationSimulator | None = None


def get_simulator(cfg: PrimitiveConfig) -> ImitationSimulator:
    """The process-wide simulator (one renderer per process), rebuilt when the scene changes."""
    global _SIMULATOR
    if _SIMULATOR is not None and _SIMULATOR.scene_cfg != cfg.scene_config():
        _SIMULATOR.close()
        _SIMULATOR = None
    if _SIMULATOR is None:
        _SIMULATOR = ImitationSimulator(cfg)
    return _SIMULATOR


def release_simulator() -> None:
    """Close the process-wide simulator and free its GL context."""
    global _SIMULATOR
    if _SIMULATOR is not None:
        _SIMULATOR.close()
        _SIMULATOR = None


def simulate_training(cfg: PrimitiveConfig) -> dict[str, np.ndarray]:
    """Simulate the training primitives.

    Returns:
        Arrays of the ``train.npz`` layout (see :func:`simulate_dataset`).
    """
    sim = get_simulator(cfg)
    names = cfg.names
    runs = [sim.run(primitive_targets(name, cfg), cfg) for name in names]
    joints = np.stack([r["joints"] for r in runs])
    prims = [Primitive.parse(n) for n in names]
    n, length = joints.shape[:2]
    return {
        "vision": np.stack([r["vision"] for r in runs]),
        "motor": cfg.codec.encode(joints),
        "codec": cfg.codec.as_array(),  # read back without fitting
        "joints": joints,
        "demo_joints": np.stack([r["demo_joints"] for r in runs]),
        "targets": np.stack([primitive_targets(p, cfg) for p in prims]).astype(np.float32),
        "idxd": np.arange(n, dtype=np.int64),
        "names": np.array(names),
        "gesture": np.array([p.gesture for p in prims]),
        "amplitudes": np.stack([amplitudes_of(p, cfg) for p in prims]),
        "labels": np.repeat(np.arange(n, dtype=np.int64)[:, None], length, axis=1),
        "gesture_labels": np.repeat(
            np.array([GESTURES.index(p.gesture) for p in prims], dtype=np.int64)[:, None], length, axis=1
        ),
    }


def _draw_generators(seed: int) -> tuple[np.random.Generator, ...]:
    """A draw's random generators: segment order, time warps, joint noise (from its seed)."""
    return tuple(np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(3))


def test_segment_orders(cfg: PrimitiveConfig) -> np.ndarray:
    """Primitive indices (into ``cfg.names``) of the segments of every ERS sequence, validation and test draws.

    Returns:
        (draws * num_test_sequences, test_segments) int64, the seeded permutations of :func:`simulate_draw`.
    """
    orders = [
        ers_segment_order(len(cfg.names), cfg.num_test_sequences, cfg.test_segments, _draw_generators(seed)[0])
        for seed in cfg.ers_seeds
    ]
    return np.concatenate(orders) if orders else np.zeros((0, cfg.test_segments), dtype=np.int64)


def sequence_plan(
    segments: np.ndarray | list[int], cfg: PrimitiveConfig, rng: np.random.Generator, time_jitter: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The demonstrator's plan of primitives performed one after the other through the home posture.

    Each segment is a primitive's trajectory (``length`` steps after its home frame) under a
    smooth random time warp (:func:`time_warp`); the sequence starts with one home frame.

    Args:
        segments: Primitive indices into ``cfg.names``.
        cfg: Generator settings.
        rng: Draws the time warps, one per segment in order.
        time_jitter: Std of the time warps (steps); ``None``: ``cfg.time_jitter``.

    Returns:
        ``plan`` (1 + len(segments) * length, 2) planned elbow angles in the learner's frame
        (degrees) and ``labels`` (same length,) the primitive index of every step (the home
        frame belongs to the first segment).
    """
    prims = [Primitive.parse(n) for n in cfg.names]
    jitter = cfg.time_jitter if time_jitter is None else float(time_jitter)
    seg_len = cfg.length
    labels = np.empty(1 + len(segments) * seg_len, dtype=np.int64)
    parts = [np.full((1, 2), cfg.home_angle)]
    labels[0] = segments[0]
    for j, p in enumerate(segments):
        tau = time_warp(seg_len, jitter, rng)
        parts.append(primitive_targets(prims[p], cfg, tau[1:]))
        labels[1 + j * seg_len : 1 + (j + 1) * seg_len] = p
    return np.concatenate(parts), labels


def simulate_draw(cfg: PrimitiveConfig, seed: int) -> dict[str, np.ndarray]:
    """Simulate one draw of ERS sequences (concatenated, time-warped, with noisy joints).

    Args:
        cfg: Generator settings.
        seed: Seed of the draw's primitive order, time warps and noise.

    Returns:
        Arrays of the ``test.npz`` layout (see :func:`simulate_dataset`).
    """
    sim = get_simulator(cfg)
    names = cfg.names
    prims = [Primitive.parse(n) for n in names]
    rng_order, rng_warp, rng_noise = _draw_generators(seed)
    order = ers_segment_order(len(names), cfg.num_test_sequences, cfg.test_segments, rng_order)
    out: dict[str, list[np.ndarray]] = {k: [] for k in ("vision", "joints", "demo_joints", "targets")}
    labels = []
    for segs in order:
        plan, seq_labels = sequence_plan(segs, cfg, rng_warp)
        labels.append(seq_labels)
        r = sim.run(plan, cfg)
        for k in ("vision", "joints", "demo_joints"):
            out[k].append(r[k])
        out["targets"].append(plan.astype(np.float32))
    labels = np.stack(labels)
    clean = np.stack(out["joints"])
    noisy = clean + rng_noise.normal(0.0, cfg.noise_std, size=clean.shape) if cfg.noise_std > 0 else clean
    noisy = np.clip(noisy, cfg.codec_low, cfg.codec_high).astype(np.float32)
    gesture_index = np.array([GESTURES.index(p.gesture) for p in prims], dtype=np.int64)
    return {
        "vision": np.stack(out["vision"]),
        "motor": cfg.codec.encode(noisy),
        "codec": cfg.codec.as_array(),
        "joints": noisy,
        "joints_clean": clean,
        "demo_joints": np.stack(out["demo_joints"]),
        "targets": np.stack(out["targets"]),
        "idxd": np.arange(len(order), dtype=np.int64),
        "names": np.array(["+".join(names[p] for p in segs) for segs in order]),
        "gesture": np.array(["+".join(prims[p].gesture for p in segs) for segs in order]),
        "segments": order,
        "labels": labels,
        "gesture_labels": gesture_index[labels],
        "draw": np.full(len(order), seed, dtype=np.int64),
    }


def concatenate_draws(draws: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Several draws of :func:`simulate_draw` as one file's arrays (``idxd`` renumbered 0..N-1)."""
    per_file = ("codec",)  # one value for the whole file, not one per sequence
    out = {k: np.concatenate([d[k] for d in draws]) for k in draws[0] if k not in per_file}
    out |= {k: draws[0][k] for k in per_file if k in draws[0]}
    out["idxd"] = np.arange(out["vision"].shape[0], dtype=np.int64)
    return out


def simulate_draws(cfg: PrimitiveConfig, seeds: list[int], problem: str) -> dict[str, np.ndarray]:
    """The draws of ``seeds``, concatenated in that order; ``ValueError(problem)`` when there are none."""
    if not seeds:
        raise ValueError(problem)
    return concatenate_draws([simulate_draw(cfg, seed) for seed in seeds])


def simulate_validation(cfg: PrimitiveConfig) -> dict[str, np.ndarray]:
    """The validation split: the draw of ``cfg.val_seed`` (the draws, concatenated, of a list of seeds)."""
    return simulate_draws(cfg, cfg.val_seeds, f"val_seed is {cfg.val_seed}: there is no validation draw to simulate")


def simulate_test(cfg: PrimitiveConfig) -> dict[str, np.ndarray]:
    """The test split: the draws of ``cfg.test_seeds``, concatenated in that order."""
    return simulate_draws(cfg, list(cfg.test_seeds), "test_seeds is empty: there is no test draw to simulate")


SPLIT_SEEDS = {"train": lambda cfg: [], "val_ers": lambda cfg: cfg.val_seeds, "test": lambda cfg: list(cfg.test_seeds)}


def split_files(cfg: PrimitiveConfig) -> tuple[str, ...]:
    """The files (splits) these settings make: ``train``, then ``val_ers`` and ``test`` where asked for."""
    ers = cfg.num_test_sequences > 0
    return ("train",) + (("val_ers",) if ers and cfg.val_seeds else ()) + (("test",) if ers and cfg.test_seeds else ())


def _sidecar(cfg: PrimitiveConfig, split: str, arrays: dict[str, np.ndarray], seconds: float) -> dict[str, Any]:
    mujoco = import_mujoco()

    return {
        "generator": "datamodules.simulation.primitives",
        "version": GENERATOR_VERSION,
        "split": split,
        "cache_key": cfg.cache_key(),
        "seeds": SPLIT_SEEDS[split](cfg),
        "config": cfg.to_dict(),
        "primitives": cfg.names,
        "arrays": {k: [list(v.shape), str(v.dtype)] for k, v in arrays.items()},
        "mujoco": mujoco.__version__,
        "mujoco_gl": os.environ.get("MUJOCO_GL"),
        "seconds": round(seconds, 3),
    }


def simulate_dataset(config: PrimitiveConfig, out_dir: str | os.PathLike) -> dict[str, Path]:
    """Simulate the training primitives and the ERS validation and test draws and save them.

    Files (each written atomically, with a JSON sidecar holding the generator
    settings, the split's seeds and the cache key):

    ``train.npz``: ``vision`` (N, L, H, W) float32 in [-1, 1]; ``motor`` (N, L, 2, S)
    softmax codes of the learner's elbows; ``joints`` (N, L, 2) the learner's elbow
    angles (degrees, [left, right]); ``demo_joints`` (N, L, 2) the demonstrator's own
    [left, right] elbows; ``targets`` (N, L, 2) the planned trajectory in the learner's
    frame; ``idxd`` (N,); ``names`` (N,) e.g. ``"L-full-half"``; ``gesture`` (N,)
    ``left`` / ``right`` / ``both``; ``amplitudes`` (N, 2) peak excursions (degrees) of
    the learner's [left, right]; ``labels`` and ``gesture_labels`` (N, L).

    ``val_ers.npz`` (the draw of ``val_seed``) and ``test.npz`` (the draws of
    ``test_seeds``, concatenated), when ``num_test_sequences`` > 0: the same keys for
    the concatenated sequences (``joints`` noisy, ``joints_clean`` before the noise),
    ``segments`` (N, test_segments) primitive indices, ``labels`` (N, L) the primitive
    index of every step, ``gesture_labels`` (N, L) indices into :data:`GESTURES`,
    ``draw`` (N,) the seed of each sequence's draw.

    Args:
        config: Generator settings.
        out_dir: Output folder (created if missing).

    Returns:
        split -> path, for the splits of :func:`split_files`.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    make = {"train": simulate_training, "val_ers": simulate_validation, "test": simulate_test}
    paths: dict[str, Path] = {}
    for split in split_files(config):
        t0 = time.perf_counter()
        arrays = make[split](config)
        side = _sidecar(config, split, arrays, time.perf_counter() - t0)
        paths[split] = save_sequences(out_dir / f"{split}.npz", sidecar=side, **arrays)
    return paths

"""MuJoCo scene of the imitation task: a demonstrator robot waves, a learner robot watches.

Two humanoid upper bodies (torso, head, two arms with a shoulder-abduction and an
elbow hinge each) stand face to face. Every joint is driven by a position actuator
(a PD servo: ``kp`` and ``kv``, plus a little joint damping and armature), so the
arms move by integrating the physics with ``mj_step``; nobody writes ``qpos`` after
the reset. The arm links have gravity compensation (``gravcomp``), as a real robot's
controller would, so the servos track without a steady gravity sag.

World frame: z up. The learner stands at the origin facing +y; the demonstrator
stands ``distance`` metres away facing -y (towards the learner). Each robot's own
right arm is on its +x side in its local frame, so the demonstrator's right arm
appears on the *left* of the learner's image. The camera sits in the learner's left
eye (just in front of its head, looking along +y), so the learner's own body lies
behind the image plane and never shows up in its view.

Looks: a plain dark backdrop and floor, matte grey torso and head, bright upper
arms and white forearms / hands, a headlight plus one directional light, no shadows
or reflections, so the demonstrator's arms dominate the 64 x 48 grayscale image.
Backdrop and floor are boxes (planes are drawn as grids) and curved geoms use a low
tessellation: with software GL (llvmpipe) a frame then takes about 0.4 ms.

``MUJOCO_GL`` defaults to ``egl`` (headless); set it before importing this module
to override (e.g. ``osmesa``). MuJoCo picks its GL backend when ``mujoco`` is first
imported (here: on first use, see :func:`import_mujoco`), so set ``MUJOCO_GL`` before
anything imports ``mujoco``. Create one :class:`FrameRenderer` per process and do
not fork after creating it (the GL context does not survive a fork).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from dataclasses import dataclass  # noqa: E402
from types import ModuleType  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

GL_BACKENDS = ("egl", "osmesa", "glfw")


class RendererError(ValueError):
    """MuJoCo cannot render here: ``MUJOCO_GL`` names no backend it knows."""


def import_mujoco() -> ModuleType:
    """``import mujoco``, with an invalid ``MUJOCO_GL`` reported as such (:class:`RendererError`).

    MuJoCo is imported on first use only (:data:`mujoco` below), so that loading cached data needs
    no renderer: a run whose primitives are already simulated starts whatever ``MUJOCO_GL`` says.
    """
    try:
        import mujoco
    except RuntimeError as e:
        if "MUJOCO_GL" not in str(e):
            raise
        raise RendererError(
            f"MUJOCO_GL={os.environ.get('MUJOCO_GL', '')!r} is not a MuJoCo rendering backend; simulating the "
            f"primitives needs one of {', '.join(GL_BACKENDS)} (MUJOCO_GL=egl renders headless)"
        ) from None
    return mujoco


class _LazyMujoco:
    """Stands in for the ``mujoco`` module until an attribute is first read."""

    def __getattr__(self, name: str) -> Any:
        return getattr(import_mujoco(), name)


mujoco = _LazyMujoco()

ROBOTS = ("learner", "demo")
SIDES = ("left", "right")
JOINTS = ("shoulder", "elbow")
CAMERA = "learner_left_eye"
STAGE_CAMERA = "stage"  # third-person view of both robots (only in a scene built with ``stage_camera``)
STAGE_SIZE = (240, 320)  # (H, W) of the stage view
ELBOW_RANGE_DEG = (0.0, 120.0)
SHOULDER_RANGE_DEG = (0.0, 110.0)

# Body geometry in metres (robot local frame: facing +y, right arm on +x, z up).
_TORSO_HALF = (0.11, 0.07, 0.17)  # box half sizes
_TORSO_Z = 0.30  # torso centre height
_SHOULDER = (0.15, 0.0, 0.44)  # right shoulder position (left is mirrored in x)
_UPPER_ARM = 0.20
_FOREARM = 0.19
_HEAD_Z = 0.56
_HEAD_R = 0.07
_EYE = (-0.03, 0.075, 0.575)  # left eye (x < 0 is the robot's left), in front of the head


@dataclass(frozen=True)
class SceneConfig:
    """Geometry, camera and servo settings of the two-robot scene.

    Attributes:
        image_height: Rendered frame height H in pixels.
        image_width: Rendered frame width W in pixels.
        distance: Distance between the two robots (metres).
        fovy: Vertical field of view of the learner's eye camera (degrees).
        look_at_height: Height (metres) of the point on the demonstrator's midline the eye
            camera is aimed at (the eye verges on the demonstrator).
        timestep: Physics time step (seconds).
        demo_kp: Demonstrator elbow servo stiffness (N m / rad).
        learner_kp: Learner elbow servo stiffness (N m / rad); softer than the
            demonstrator's, so the imitation lags a little.
        dampratio: Servo damping as a ratio of critical damping (MuJoCo computes the
            velocity gain kv from the joint inertia); 1 is critically damped.
        shoulder_kp_scale: Shoulder servo stiffness relative to the elbow's (the
            shoulder carries the whole arm and should hold still).
        joint_damping: Passive joint damping of every hinge (N m s / rad).
        stage_camera: Add the third-person camera :data:`STAGE_CAMERA` (behind the learner's
            left shoulder, looking at both robots) and an offscreen buffer of :data:`STAGE_SIZE`,
            for pictures of the live imitation. Off by default: the scene of the training data
            (and so its cache key) stays as it is, and the learner's eye camera is the same either way.
    """

    image_height: int = 48
    image_width: int = 64
    distance: float = 1.6
    fovy: float = 36.0
    look_at_height: float = 0.42
    timestep: float = 0.002
    demo_kp: float = 16.0
    learner_kp: float = 8.0
    dampratio: float = 1.3
    shoulder_kp_scale: float = 5.0
    joint_damping: float = 0.05
    stage_camera: bool = False


def _f(*v: float) -> str:
    return " ".join(f"{x:.6g}" for x in v)


def _arm_xml(robot: str, side: str) -> str:
    """One arm: shoulder-abduction hinge, upper arm, elbow hinge, forearm and hand.

    At zero angles the arm hangs down; positive shoulder angles raise it sideways in
    the frontal plane, positive elbow angles flex the forearm upwards (towards the head).
    """
    sx = 1.0 if side == "right" else -1.0
    axis = _f(0, -sx, 0)  # right arm rotates about -y, left about +y: both flex "outward/up"
    n = f"{robot}_{side}"
    lo_s, hi_s = np.radians(SHOULDER_RANGE_DEG)
    lo_e, hi_e = np.radians(ELBOW_RANGE_DEG)
    return f"""
      <body name="{n}_upper_arm" pos="{_f(sx * _SHOULDER[0], _SHOULDER[1], _SHOULDER[2])}" gravcomp="1">
        <joint name="{n}_shoulder" type="hinge" axis="{axis}" range="{_f(lo_s, hi_s)}"/>
        <geom name="{n}_shoulder_ball" type="sphere" size="0.038" material="{robot}_upper"/>
        <geom name="{n}_upper_arm" type="capsule" fromto="0 0 0 0 0 {-_UPPER_ARM}" size="0.035"
              material="{robot}_upper"/>
        <body name="{n}_forearm" pos="0 0 {-_UPPER_ARM}" gravcomp="1">
          <joint name="{n}_elbow" type="hinge" axis="{axis}" range="{_f(lo_e, hi_e)}"/>
          <geom name="{n}_forearm" type="capsule" fromto="0 0 0 0 0 {-_FOREARM}" size="0.032"
                material="{robot}_fore"/>
          <geom name="{n}_hand" type="sphere" pos="0 0 {-_FOREARM - 0.02}" size="0.045"
                material="{robot}_fore"/>
        </body>
      </body>"""


def _robot_xml(robot: str, pos: tuple[float, float, float], yaw_deg: float) -> str:
    """A fixed-base upper body (no free joint): torso, neck, head, eyes and two arms."""
    eyes = "".join(
        f'<geom name="{robot}_eye_{s}" type="sphere" pos="{_f(sx * abs(_EYE[0]), _HEAD_R * 0.85, _EYE[2])}" '
        f'size="0.014" material="{robot}_eye"/>'
        for s, sx in (("left", -1.0), ("right", 1.0))
    )
    return f"""
    <body name="{robot}" pos="{_f(*pos)}" euler="0 0 {np.radians(yaw_deg):.9g}">
      <geom name="{robot}_torso" type="box" pos="0 0 {_TORSO_Z}" size="{_f(*_TORSO_HALF)}"
            material="{robot}_body"/>
      <geom name="{robot}_waist" type="cylinder" pos="0 0 0.07" size="0.07 0.07" material="{robot}_body"/>
      <geom name="{robot}_neck" type="capsule" fromto="0 0 0.46 0 0 0.50" size="0.025"
            material="{robot}_body"/>
      <geom name="{robot}_head" type="sphere" pos="0 0 {_HEAD_Z}" size="{_HEAD_R}" material="{robot}_head"/>
      {eyes}
      {_arm_xml(robot, "left")}
      {_arm_xml(robot, "right")}
    </body>"""


def _look_at_axes(pos: np.ndarray, target: np.ndarray) -> str:
    """MJCF ``xyaxes`` of a camera at ``pos`` looking at ``target`` with the world z axis up."""
    view = (target - pos) / np.linalg.norm(target - pos)
    x_cam = np.cross(view, [0.0, 0.0, 1.0])  # camera looks along -z_cam; x_cam is image right
    x_cam /= np.linalg.norm(x_cam)
    return _f(*x_cam, *np.cross(x_cam, view))


def _stage_camera_xml(cfg: SceneConfig) -> str:
    """The third-person camera: behind and above the learner's left shoulder, aimed between the robots."""
    pos = np.array([-1.0, -1.3, 1.1])
    target = np.array([0.15, 0.5 * cfg.distance, 0.36])
    return f'<camera name="{STAGE_CAMERA}" pos="{_f(*pos)}" xyaxes="{_look_at_axes(pos, target)}" fovy="40"/>'


def build_scene_xml(cfg: SceneConfig | None = None) -> str:
    """Return the MJCF text of the two-robot scene.

    Args:
        cfg: Scene settings; defaults to :class:`SceneConfig`.
    """
    cfg = cfg or SceneConfig()
    actuators = []
    for robot in ROBOTS:
        kp = cfg.learner_kp if robot == "learner" else cfg.demo_kp
        for side in SIDES:
            for joint in JOINTS:
                rng = np.radians(ELBOW_RANGE_DEG if joint == "elbow" else SHOULDER_RANGE_DEG)
                gain = kp * (cfg.shoulder_kp_scale if joint == "shoulder" else 1.0)
                name = f"{robot}_{side}_{joint}"
                actuators.append(
                    f'<position name="{name}" joint="{name}" kp="{gain:.6g}" dampratio="{cfg.dampratio:.6g}" '
                    f'ctrlrange="{_f(*rng)}" forcerange="-30 30"/>'
                )
    eye = np.array(_EYE)
    view = np.array([0.0, cfg.distance, cfg.look_at_height]) - eye
    view /= np.linalg.norm(view)
    x_cam = np.cross(view, [0.0, 0.0, 1.0])  # camera looks along -z_cam; x_cam is image right
    x_cam /= np.linalg.norm(x_cam)
    y_cam = np.cross(x_cam, view)  # image up
    xyaxes = _f(*x_cam, *y_cam)
    off_w = max(cfg.image_width, 64)
    off_h = max(cfg.image_height, 48)
    stage = ""
    if cfg.stage_camera:
        off_h, off_w = max(off_h, STAGE_SIZE[0]), max(off_w, STAGE_SIZE[1])
        stage = "\n    " + _stage_camera_xml(cfg)
    return f"""<mujoco model="pvmdnn_imitation">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{cfg.timestep:.6g}" integrator="implicitfast" gravity="0 0 -9.81">
    <flag contact="disable"/>
  </option>
  <visual>
    <global offwidth="{off_w}" offheight="{off_h}"/>
    <quality shadowsize="0" offsamples="0" numslices="12" numstacks="8" numquads="1"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.45 0.45 0.45" specular="0 0 0"/>
    <map znear="0.01"/>
  </visual>
  <default>
    <joint damping="{cfg.joint_damping:.6g}" armature="0.002"/>
    <geom contype="0" conaffinity="0" density="800"/>
  </default>
  <asset>
    <material name="backdrop" rgba="0.06 0.06 0.07 1" specular="0" shininess="0" reflectance="0"/>
    <material name="floor" rgba="0.12 0.12 0.12 1" specular="0" shininess="0" reflectance="0"/>
    <material name="demo_body" rgba="0.32 0.33 0.36 1" specular="0" shininess="0"/>
    <material name="demo_head" rgba="0.45 0.45 0.48 1" specular="0" shininess="0"/>
    <material name="demo_eye" rgba="0.05 0.05 0.05 1" specular="0" shininess="0"/>
    <material name="demo_upper" rgba="0.80 0.80 0.78 1" specular="0" shininess="0"/>
    <material name="demo_fore" rgba="1 1 1 1" specular="0" shininess="0"/>
    <material name="learner_body" rgba="0.3 0.35 0.45 1" specular="0" shininess="0"/>
    <material name="learner_head" rgba="0.4 0.45 0.55 1" specular="0" shininess="0"/>
    <material name="learner_eye" rgba="0.05 0.05 0.05 1" specular="0" shininess="0"/>
    <material name="learner_upper" rgba="0.6 0.65 0.75 1" specular="0" shininess="0"/>
    <material name="learner_fore" rgba="0.7 0.75 0.85 1" specular="0" shininess="0"/>
  </asset>
  <worldbody>
    <light name="key" directional="true" pos="0 0 3" dir="0 0.4 -1" diffuse="0.5 0.5 0.5"
           specular="0 0 0" castshadow="false"/>
    <geom name="floor" type="box" pos="0 0 -0.05" size="4 4 0.05" material="floor"/>
    <geom name="backdrop" type="box" pos="0 {cfg.distance + 0.9:.6g} 1" size="4 0.05 2" material="backdrop"/>
    {_robot_xml("learner", (0.0, 0.0, 0.0), 0.0)}
    {_robot_xml("demo", (0.0, cfg.distance, 0.0), 180.0)}
    <camera name="{CAMERA}" pos="{_f(*eye)}" xyaxes="{xyaxes}" fovy="{cfg.fovy:.6g}"/>{stage}
  </worldbody>
  <actuator>
    {chr(10).join("    " + a for a in actuators)}
  </actuator>
</mujoco>
"""


class TwoRobotScene:
    """The compiled model, its data and named accessors for the four arm joints of each robot.

    Angles at this interface are in degrees and ordered ``[left, right]`` per robot
    (each robot's own left and right).

    Args:
        cfg: Scene settings; defaults to :class:`SceneConfig`.
    """

    def __init__(self, cfg: SceneConfig | None = None) -> None:
        self.cfg = cfg or SceneConfig()
        self.xml = build_scene_xml(self.cfg)
        self.model = mujoco.MjModel.from_xml_string(self.xml)
        self.data = mujoco.MjData(self.model)
        self._qadr: dict[tuple[str, str], np.ndarray] = {}
        self._act: dict[tuple[str, str], np.ndarray] = {}
        for robot in ROBOTS:
            for joint in JOINTS:
                names = [f"{robot}_{side}_{joint}" for side in SIDES]
                jids = [mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in names]
                aids = [mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in names]
                self._qadr[robot, joint] = np.array([self.model.jnt_qposadr[j] for j in jids])
                self._act[robot, joint] = np.array(aids)

    @property
    def substeps_per_second(self) -> float:
        """Physics steps per simulated second."""
        return 1.0 / self.model.opt.timestep

    def reset(self, shoulder_deg: float, elbow_deg: dict[str, np.ndarray]) -> None:
        """Reset the simulation to a resting posture and hold it with the servos.

        Writes ``qpos`` and the servo targets once (the initial condition) and calls
        ``mj_forward``; everything afterwards moves by :meth:`step`.

        Args:
            shoulder_deg: Shoulder abduction of all four arms (degrees).
            elbow_deg: ``{"learner": [left, right], "demo": [left, right]}`` elbow angles.
        """
        mujoco.mj_resetData(self.model, self.data)
        for robot in ROBOTS:
            sh = np.radians(np.full(2, shoulder_deg, dtype=np.float64))
            el = np.radians(np.asarray(elbow_deg[robot], dtype=np.float64))
            self.data.qpos[self._qadr[robot, "shoulder"]] = sh
            self.data.qpos[self._qadr[robot, "elbow"]] = el
            self.data.ctrl[self._act[robot, "shoulder"]] = sh
            self.data.ctrl[self._act[robot, "elbow"]] = el
        mujoco.mj_forward(self.model, self.data)

    def angles(self, robot: str, joint: str = "elbow") -> np.ndarray:
        """Current ``[left, right]`` angles of one joint pair of a robot, in degrees."""
        return np.degrees(self.data.qpos[self._qadr[robot, joint]])

    def set_targets(self, robot: str, joint: str, deg: np.ndarray) -> None:
        """Set the servo targets of one joint pair (``[left, right]``, degrees, clipped to range)."""
        lo, hi = ELBOW_RANGE_DEG if joint == "elbow" else SHOULDER_RANGE_DEG
        self.data.ctrl[self._act[robot, joint]] = np.radians(np.clip(deg, lo, hi))

    def step(self, n: int = 1) -> None:
        """Advance the physics by ``n`` time steps."""
        mujoco.mj_step(self.model, self.data, nstep=n)


class FrameRenderer:
    """Offscreen grayscale renderer of the learner's left-eye camera.

    Shadows, reflections, skybox, fog and haze are switched off (a 64 x 48 frame then
    takes well under a millisecond). Frames are converted to grayscale (ITU-R 601
    luma) and normalised to [-1, 1].

    Args:
        model: The compiled model.
        height: Image height H (the renderer takes height first).
        width: Image width W.
        camera: Name of the camera to render.
    """

    def __init__(self, model: mujoco.MjModel, height: int, width: int, camera: str = CAMERA) -> None:
        self.renderer = mujoco.Renderer(model, height, width)
        flags = self.renderer.scene.flags
        for flag in ("mjRND_SHADOW", "mjRND_REFLECTION", "mjRND_SKYBOX", "mjRND_FOG", "mjRND_HAZE"):
            flags[getattr(mujoco.mjtRndFlag, flag)] = False
        self.option = mujoco.MjvOption()
        self.camera = camera
        self._rgb = np.empty((height, width, 3), dtype=np.uint8)
        self._luma = np.array([0.299, 0.587, 0.114], dtype=np.float32) * (2.0 / 255.0)

    def render_rgb(self, data: mujoco.MjData) -> np.ndarray:
        """Render the camera view as an (H, W, 3) uint8 RGB image (``mj_forward`` must have run)."""
        self.renderer.update_scene(data, self.camera, self.option)
        return self.renderer.render(out=self._rgb).copy()

    def render(self, data: mujoco.MjData) -> np.ndarray:
        """Render the camera view as an (H, W) float32 grayscale image in [-1, 1]."""
        self.renderer.update_scene(data, self.camera, self.option)
        rgb = self.renderer.render(out=self._rgb)
        gray = rgb.astype(np.float32) @ self._luma - 1.0
        return np.clip(gray, -1.0, 1.0)

    def close(self) -> None:
        """Free the GL context."""
        self.renderer.close()

"""P-VMDNN: the visual pathway (P-MSTRNN variant), the proprioceptive pathway (MTRNN),
their lateral coupling at the slow layers, and rollouts in explicit modes.

Plain PyTorch; no Lightning import. Symbols follow Hwang et al. (2017):

Visual pathway, Eq. (1)-(2), with * a convolution (transposed for top-down and lateral):

    u_i^t = (1 - 1/τ_i) u_i^{t-1} + 1/τ_i ( Σ_j k_ij * v_j^{t-1} [+ Σ_{k∈P_S} k_ik * y_k^{t-1}] + b_i )   i ∈ V_S
    u_i^t = (1 - 1/τ_i) u_i^{t-1} + 1/τ_i ( Σ_{j∈V_F,V_M,V_S} k_ij * v_j^{t-1} + b_i )                     i ∈ V_M
    u_i^t = (1 - 1/τ_i) u_i^{t-1} + 1/τ_i ( Σ_{j∈V_F,V_M} k_ij * v_j^{t-1} + Σ_{k∈V_I} k_ik * V_k^t + b_i ) i ∈ V_F
    u_i^t = Σ_{j∈V_F} k_ij * v_j^t + b_i                                                                 i ∈ V_O (τ=1)
    v_i^t = tanh(u_i^t) for V_O,  1.7159 tanh(2/3 u_i^t) otherwise

Proprioceptive pathway, Eq. (3)-(4):

    u_i^t = (1 - 1/τ_i) u_i^{t-1} + 1/τ_i ( Σ_{j∈P_M,P_S} w_ij y_j^{t-1} + Σ_{k∈V_S} k_ik * v_k^t + b_i )   i ∈ P_S
    u_i^t = (1 - 1/τ_i) u_i^{t-1} + 1/τ_i ( Σ_{j∈P_F,P_M,P_S} w_ij y_j^{t-1} + b_i )                       i ∈ P_M
    u_i^t = (1 - 1/τ_i) u_i^{t-1} + 1/τ_i ( Σ_{j∈P_F,P_M} w_ij y_j^{t-1} + Σ_{k∈P_I} w_ik P_k^t + b_i )    i ∈ P_F
    u_i^t = Σ_{j∈P_F} w_ij y_j^t + b_i                                                                   i ∈ P_O (τ=1)
    y_i^t = softmax of u over each joint's group for P_O,  1.7159 tanh(2/3 u_i^t) otherwise

Mind the time indices of the lateral coupling: V_S at t reads P_S at t-1, while P_S at t
reads V_S at t (so the visual pathway is stepped first). ``lateral_timing="previous"`` makes P_S
read V_S at t-1 too, as the authors' TensorFlow release does (not the paper; off by default).
The initial activations of the context layers are tanh(u^0) (the paper: "a typical hyperbolic tangent was used for ...
the initial states").

Layer keys: ``VF, VM, VS`` (visual, maps (C, H, W)) and ``PF, PM, PS`` (proprioceptive, (N,)).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from pvmdnn.config import ProprioceptivePathwayConfig, VisualPathwayConfig
from pvmdnn.dynamics import DYNAMICS, Dynamics, context_activation, dynamics_named
from pvmdnn.fast import fast_rollout
from pvmdnn.states import (  # noqa: F401  (re-exported: the names users import from pvmdnn.network)
    FAST_LAYERS,
    LAYERS,
    MODES,
    PROPRIO_LAYERS,
    SLOW_LAYERS,
    VISUAL_LAYERS,
    Mode,
    Rollout,
    State,
)


def _leak(u: Tensor, drive: Tensor, tau: float) -> Tensor:
    """Leaky integrator: u^t = (1 - 1/τ) u^{t-1} + (1/τ) drive."""
    return (1.0 - 1.0 / tau) * u + drive / tau


def _uniform(shape: tuple[int, ...], fan_in: int) -> nn.Parameter:
    bound = 1.0 / math.sqrt(fan_in)
    return nn.Parameter(torch.empty(shape).uniform_(-bound, bound))


class VisualPathway(nn.Module):
    """V_I → V_F → V_M → V_S feature maps with top-down transposed convolutions and V_O.

    Kernels are stored as raw tensors so that every implementation of the equations
    (the one-op-per-term reference below, fused fast paths) shares one set of weights:

    ``k_in`` V_I→V_F (C_F, 1, k0, k0); ``k_fm`` V_F→V_M (C_M, C_F, k1, k1);
    ``k_ms`` V_M→V_S (C_S, C_M, k2, k2); ``k_mf`` V_M→V_F transposed (C_M, C_F, k1, k1);
    ``k_sm`` V_S→V_M transposed (C_S, C_M, k2, k2); ``k_out`` V_F→V_O transposed (C_F, 1, k0, k0);
    ``k_rec_*`` recurrent (C, C, r, r); one bias per feature map ``b_*``.
    """

    def __init__(self, image_size: tuple[int, int], config: VisualPathwayConfig) -> None:
        super().__init__()
        self.config = config
        self.image_size = (int(image_size[0]), int(image_size[1]))
        c_f, c_m, c_s = config.channels
        k0, k1, k2 = config.kernels
        s0, s1, s2 = config.strides
        r = config.recurrent_kernel
        sizes = [self.image_size]
        pads = []
        for k, s in zip(config.kernels, config.strides, strict=True):
            h, w = sizes[-1]
            if h < k or w < k:
                raise ValueError(
                    f"visual pathway: a {k}x{k} kernel does not fit maps of {h}x{w} "
                    f"(image_size={self.image_size}, kernels={config.kernels})"
                )
            sizes.append(((h - k) // s + 1, (w - k) // s + 1))
            pads.append(((h - k) % s, (w - k) % s))  # output_padding of the transposed twin
        self.map_sizes = {"VI": sizes[0], "VF": sizes[1], "VM": sizes[2], "VS": sizes[3]}
        self.output_padding = {"out": pads[0], "mf": pads[1], "sm": pads[2]}
        self.channels = {"VF": c_f, "VM": c_m, "VS": c_s}
        self.tau = dict(zip(VISUAL_LAYERS, config.tau, strict=True))
        self.strides = (s0, s1, s2)
        # TF 'SAME' padding for the recurrent kernel: (left, right, top, bottom).
        self.rec_pad = ((r - 1) // 2, r // 2, (r - 1) // 2, r // 2)

        self.k_in = _uniform((c_f, 1, k0, k0), k0 * k0)
        self.k_fm = _uniform((c_m, c_f, k1, k1), c_f * k1 * k1)
        self.k_ms = _uniform((c_s, c_m, k2, k2), c_m * k2 * k2)
        self.k_mf = _uniform((c_m, c_f, k1, k1), c_m * k1 * k1)
        self.k_sm = _uniform((c_s, c_m, k2, k2), c_s * k2 * k2)
        self.k_out = _uniform((c_f, 1, k0, k0), c_f * k0 * k0)
        self.k_rec_f = _uniform((c_f, c_f, r, r), c_f * r * r)
        self.k_rec_m = _uniform((c_m, c_m, r, r), c_m * r * r)
        self.k_rec_s = _uniform((c_s, c_s, r, r), c_s * r * r)
        self.b_f = nn.Parameter(torch.zeros(c_f))
        self.b_m = nn.Parameter(torch.zeros(c_m))
        self.b_s = nn.Parameter(torch.zeros(c_s))
        self.b_out = nn.Parameter(torch.zeros(1))

    def layer_shape(self, layer: str) -> tuple[int, int, int]:
        return (self.channels[layer], *self.map_sizes[layer])

    def recurrent(self, v: Tensor, k: Tensor) -> Tensor:
        """'Same' convolution within a layer (asymmetric pad for even kernels)."""
        return F.conv2d(F.pad(v, self.rec_pad), k)

    def step(
        self,
        u: dict[str, Tensor],
        v: dict[str, Tensor],
        vision_in: Tensor,
        lateral: Tensor,
        passed: dict[str, Tensor] | None = None,
        output_activation=torch.tanh,
    ) -> tuple[dict[str, Tensor], dict[str, Tensor], Tensor]:
        """One step of Eq. (1)-(2), one op per term.

        Args:
            u: Internal states at t-1, layer -> (B, C, H, W).
            v: Activations at t-1.
            vision_in: V^t, (B, H, W).
            lateral: Σ_{k∈P_S} k_ik * y_k^{t-1}, already mapped onto V_S, (B, C_S, H_S, W_S).
            passed: What the layers pass to each other (:meth:`Dynamics.passed`); default ``v``, Eq. (1).
            output_activation: V_O's activation (Eq. (2): tanh).

        Returns:
            (u^t, v^t, V_O^t) with V_O^t of shape (B, H, W).
        """
        s0, s1, s2 = self.strides
        op = self.output_padding
        p = v if passed is None else passed
        x = vision_in.unsqueeze(1)  # (B, 1, H, W)
        bias = {"VF": self.b_f, "VM": self.b_m, "VS": self.b_s}
        drive = {
            "VF": self.recurrent(v["VF"], self.k_rec_f)
            + F.conv_transpose2d(p["VM"], self.k_mf, stride=s1, output_padding=op["mf"])
            + F.conv2d(x, self.k_in, stride=s0),
            "VM": self.recurrent(v["VM"], self.k_rec_m)
            + F.conv2d(p["VF"], self.k_fm, stride=s1)
            + F.conv_transpose2d(p["VS"], self.k_sm, stride=s2, output_padding=op["sm"]),
            "VS": self.recurrent(v["VS"], self.k_rec_s) + F.conv2d(p["VM"], self.k_ms, stride=s2) + lateral,
        }
        u_new = {k: _leak(u[k], drive[k] + bias[k].view(1, -1, 1, 1), self.tau[k]) for k in VISUAL_LAYERS}
        v_new = {k: context_activation(x) for k, x in u_new.items()}
        u_out = F.conv_transpose2d(v_new["VF"], self.k_out, stride=s0, output_padding=op["out"]) + self.b_out
        return u_new, v_new, output_activation(u_out).squeeze(1)  # (B, H, W)


class ProprioceptivePathway(nn.Module):
    """P_I → P_F → P_M → P_S leaky-integrator neurons (MTRNN) and the softmax output P_O.

    Weights (out, in): ``w_in`` P_I→P_F, ``w_ff``/``w_mm``/``w_ss`` recurrent,
    ``w_mf`` P_M→P_F and ``w_sm`` P_S→P_M top-down, ``w_fm`` P_F→P_M and
    ``w_ms`` P_M→P_S bottom-up, ``w_out`` P_F→P_O; biases ``b_*``.
    """

    def __init__(self, num_joints: int, softmax_units: int, config: ProprioceptivePathwayConfig) -> None:
        super().__init__()
        if num_joints < 1 or softmax_units < 2:
            raise ValueError(f"need num_joints >= 1 and softmax_units >= 2, got {num_joints}, {softmax_units}")
        self.config = config
        self.num_joints = int(num_joints)
        self.softmax_units = int(softmax_units)
        n_in = self.num_joints * self.softmax_units
        n_f, n_m, n_s = config.units
        self.units = {"PF": n_f, "PM": n_m, "PS": n_s}
        self.tau = dict(zip(PROPRIO_LAYERS, config.tau, strict=True))
        self.w_in = _uniform((n_f, n_in), n_in)
        self.w_ff = _uniform((n_f, n_f), n_f)
        self.w_mf = _uniform((n_f, n_m), n_m)
        self.w_fm = _uniform((n_m, n_f), n_f)
        self.w_mm = _uniform((n_m, n_m), n_m)
        self.w_sm = _uniform((n_m, n_s), n_s)
        self.w_ms = _uniform((n_s, n_m), n_m)
        self.w_ss = _uniform((n_s, n_s), n_s)
        self.w_out = _uniform((n_in, n_f), n_f)
        self.b_f = nn.Parameter(torch.zeros(n_f))
        self.b_m = nn.Parameter(torch.zeros(n_m))
        self.b_s = nn.Parameter(torch.zeros(n_s))
        self.b_out = nn.Parameter(torch.zeros(n_in))

    def layer_shape(self, layer: str) -> tuple[int]:
        return (self.units[layer],)

    def step(
        self,
        u: dict[str, Tensor],
        y: dict[str, Tensor],
        motor_in: Tensor,
        lateral: Tensor,
        passed: dict[str, Tensor] | None = None,
    ) -> tuple[dict[str, Tensor], dict[str, Tensor], Tensor]:
        """One step of Eq. (3)-(4), one op per term.

        Args:
            u: Internal states at t-1, layer -> (B, N).
            y: Activations at t-1.
            motor_in: P^t, (B, D, S) softmax codes.
            lateral: Σ_{k∈V_S} k_ik * v_k^t mapped onto P_S, (B, N_S).
            passed: What the layers pass to each other (:meth:`Dynamics.passed`); default ``y``, Eq. (3).

        Returns:
            (u^t, y^t, log P_O^t) with log P_O^t of shape (B, D, S).
        """
        p = motor_in.flatten(1)  # (B, D*S)
        q = y if passed is None else passed
        drive = {
            "PF": y["PF"] @ self.w_ff.T + q["PM"] @ self.w_mf.T + p @ self.w_in.T + self.b_f,
            "PM": y["PM"] @ self.w_mm.T + q["PF"] @ self.w_fm.T + q["PS"] @ self.w_sm.T + self.b_m,
            "PS": y["PS"] @ self.w_ss.T + q["PM"] @ self.w_ms.T + lateral + self.b_s,
        }
        u_new = {k: _leak(u[k], drive[k], self.tau[k]) for k in PROPRIO_LAYERS}
        y_new = {k: context_activation(x) for k, x in u_new.items()}
        u_out = y_new["PF"] @ self.w_out.T + self.b_out  # (B, D*S)
        u_out = u_out.view(-1, self.num_joints, self.softmax_units)  # (B, D, S)
        return u_new, y_new, torch.log_softmax(u_out, dim=-1)


class PVMDNN(nn.Module):
    """The two pathways, the lateral kernels between V_S and P_S, and learned initial states.

    Args:
        image_size: (H, W) of V_I / V_O. Paper: (48, 64).
        num_joints: D joints in P_I / P_O. Paper: 2.
        softmax_units: S softmax units per joint. Paper: 10.
        num_sequences: Training sequences, one learned u^0 each. Paper: 16.
        visual: Visual pathway sizes (Table 1 by default).
        proprio: Proprioceptive pathway sizes (Table 1 by default).
        impl: Which implementation of the equations runs rollouts: ``"reference"`` (one
            op per term, :meth:`step`) or ``"fast"`` (:mod:`pvmdnn.fast`, same weights).
        lateral_timing: ``"paper"`` (Eq. (1), (3): V_S^t reads y_{P_S}^{t-1}, P_S^t reads v_{V_S}^t) or
            ``"previous"`` (both read the other slow layer at t-1, the authors' release).
        dynamics: ``"paper"`` (Eq. (1)-(4)) or ``"release"`` (what the authors' TensorFlow release
            computes: :mod:`pvmdnn.dynamics`; it implies ``lateral_timing="previous"`` and runs on
            ``impl="reference"`` only).
    """

    IMPLS = ("reference", "fast")
    LATERAL_TIMINGS = ("paper", "previous")
    DYNAMICS = tuple(DYNAMICS)

    def __init__(
        self,
        image_size: tuple[int, int] = (48, 64),
        num_joints: int = 2,
        softmax_units: int = 10,
        num_sequences: int = 16,
        visual: VisualPathwayConfig | None = None,
        proprio: ProprioceptivePathwayConfig | None = None,
        impl: str = "fast",
        lateral_timing: str = "paper",
        dynamics: str = "paper",
    ) -> None:
        super().__init__()
        if impl not in self.IMPLS:
            raise ValueError(f"impl must be one of {self.IMPLS}, got {impl!r}")
        if lateral_timing not in self.LATERAL_TIMINGS:
            raise ValueError(f"lateral_timing must be one of {self.LATERAL_TIMINGS}, got {lateral_timing!r}")
        self.dynamics: Dynamics = dynamics_named(dynamics)
        self.impl = impl
        self.lateral_timing = "previous" if self.dynamics.lateral_previous else lateral_timing
        self._check_impl()
        if num_sequences < 1:
            raise ValueError(f"num_sequences must be >= 1, got {num_sequences}")
        self.visual = VisualPathway(image_size, visual or VisualPathwayConfig())
        self.proprio = ProprioceptivePathway(num_joints, softmax_units, proprio or ProprioceptivePathwayConfig())
        c_s, h_s, w_s = self.visual.layer_shape("VS")
        n_s = self.proprio.units["PS"]
        # Lateral kernels of the size of V_S (Table 1: 13x9): P_S(t-1) -> V_S is a transposed
        # convolution of the 1x1 'map' P_S; V_S(t) -> P_S a valid convolution over all of V_S.
        self.k_p2v = _uniform((n_s, c_s, h_s, w_s), n_s)
        self.k_v2p = _uniform((n_s, c_s, h_s, w_s), c_s * h_s * w_s)
        self.num_sequences = int(num_sequences)
        self.initial_states = nn.ParameterDict(
            {k: nn.Parameter(torch.zeros(num_sequences, *self.layer_shape(k))) for k in LAYERS}
        )

    def _check_impl(self) -> None:
        if self.impl == "fast" and self.dynamics.name != "paper":
            raise ValueError(
                f"dynamics {self.dynamics.name!r} runs on impl 'reference' only (the fast path hand-writes the "
                "paper's dynamics): set model.init_args.impl: reference"
            )

    def initial_state(self, u0: dict[str, Tensor]) -> State:
        """The State a rollout starts from, given initial internal states u^0 (:meth:`Dynamics.initial_state`)."""
        return self.dynamics.initial_state(u0)

    # ------------------------------------------------------------------ sizes and states
    @property
    def image_size(self) -> tuple[int, int]:
        return self.visual.image_size

    @property
    def num_joints(self) -> int:
        return self.proprio.num_joints

    @property
    def softmax_units(self) -> int:
        return self.proprio.softmax_units

    def layer_shape(self, layer: str) -> tuple[int, ...]:
        return self.visual.layer_shape(layer) if layer in VISUAL_LAYERS else self.proprio.layer_shape(layer)

    def weights(self) -> list[nn.Parameter]:
        """Kernels, weights and biases (everything but the initial states)."""
        return [p for n, p in self.named_parameters() if not n.startswith("initial_states.")]

    def learned_initial_internal(self, index: Tensor) -> dict[str, Tensor]:
        """u^0 of the training sequences ``index`` (B,), layer -> (B, *shape)."""
        return {k: p[index] for k, p in self.initial_states.items()}

    def check_batch(self, batch: dict[str, Tensor]) -> None:
        """A ValueError unless ``batch`` has ``vision`` (B, L, H, W), ``motor`` (B, L, D, S) of this network's
        sizes and ``idxd`` (B,) indices of its learned initial states."""
        v, m, idx = batch["vision"], batch["motor"], batch["idxd"]
        if v.dim() != 4 or tuple(v.shape[2:]) != self.image_size:
            raise ValueError(
                f"batch 'vision' must be (B, L, {self.image_size[0]}, {self.image_size[1]}), got {tuple(v.shape)}"
            )
        want = (self.num_joints, self.softmax_units)
        if m.dim() != 4 or tuple(m.shape[2:]) != want:
            raise ValueError(f"batch 'motor' must be (B, L, {want[0]}, {want[1]}), got {tuple(m.shape)}")
        if int(idx.max()) >= self.num_sequences:
            raise ValueError(
                f"batch 'idxd' holds sequence index {int(idx.max())} but the model has "
                f"{self.num_sequences} learned initial states"
            )

    def neutral_initial_internal(self, batch_size: int) -> dict[str, Tensor]:
        """Neutral u^0 = 0 for ``batch_size`` sequences."""
        ref = self.visual.b_f
        return {k: ref.new_zeros(batch_size, *self.layer_shape(k)) for k in LAYERS}

    # ------------------------------------------------------------------ dynamics
    def step(self, state: State, vision_in: Tensor, motor_in: Tensor) -> tuple[State, Tensor, Tensor]:
        """One time step of Eq. (1)-(4).

        Args:
            state: u^{t-1}, v^{t-1} of every layer.
            vision_in: V^t, (B, H, W).
            motor_in: P^t, (B, D, S).

        Returns:
            (state^t, V_O^t (B, H, W), log P_O^t (B, D, S)).
        """
        dyn = self.dynamics
        passed = dyn.passed(state)  # v (the paper) or u (the release) of every layer at t-1
        y_ps = passed["PS"]  # (B, N_S) at t-1
        lat_v = F.conv_transpose2d(y_ps.view(-1, y_ps.shape[1], 1, 1), self.k_p2v)  # (B, C_S, H_S, W_S)
        u_v, v_v, vision_out = self.visual.step(state.u, state.v, vision_in, lat_v, passed, dyn.vision_activation)
        previous = self.lateral_timing == "previous"
        v_s = passed["VS"] if previous else dyn.passed(State(u_v, v_v))["VS"]  # V_S at t-1 or at t
        lat_p = F.conv2d(v_s, self.k_v2p).flatten(1)  # (B, N_S)
        u_p, y_p, motor_log = self.proprio.step(state.u, state.v, motor_in, lat_p, passed)
        return State({**u_v, **u_p}, {**v_v, **y_p}), vision_out, motor_log

    def rollout(
        self,
        initial: State | dict[str, Tensor],
        steps: int,
        mode: Mode,
        vision: Tensor,
        motor: Tensor,
        record: tuple[str, ...] | str = (),
        teacher_forcing: float = 0.0,
    ) -> Rollout:
        """Roll the network forward ``steps`` steps.

        Inputs at step t are, per modality, the external signal ``vision[:, t]`` /
        ``motor[:, t]`` if that modality is external in ``mode`` (and always at t=0),
        otherwise the network's own prediction from step t-1:

        - ``closed``: both predictions fed back (mental simulation; training).
        - ``open``: both inputs external (sensory entrainment).
        - ``vision_external``: vision external, proprioception fed back (visual entrainment).
        - ``motor_external``: proprioception external, vision fed back (proprioceptive entrainment).

        Args:
            initial: A :class:`State`, or internal states u^0 (layer -> (B, *shape)), whose
                activations are then tanh(u^0) (:meth:`initial_state`).
            steps: Number of steps T.
            mode: One of :data:`MODES`.
            vision: External frames (B, T_ext, H, W); closed loop uses only ``[:, 0]``.
            motor: External softmax codes (B, T_ext, D, S).
            record: Layers whose u and v to return over time (``"all"`` for every layer).
            teacher_forcing: β in [0, 1]. A fed-back modality's input at t > 0 becomes
                (1 - β)·prediction^{t-1} + β·external^t (the MTRNN papers' mix of closed- and
                open-loop input, a training aid); 0 is pure feedback, the paper's closed loop.
                With β > 0 the fed-back modalities need ``steps`` external steps too.

        Returns:
            A :class:`Rollout`.
        """
        if mode not in MODES:
            raise ValueError(f"unknown rollout mode {mode!r}; expected one of {MODES}")
        if not 0.0 <= teacher_forcing <= 1.0:
            raise ValueError(f"teacher_forcing must be in [0, 1], got {teacher_forcing}")
        beta = float(teacher_forcing)
        vision_ext = mode in ("open", "vision_external")
        motor_ext = mode in ("open", "motor_external")
        for name, x, ext in (("vision", vision, vision_ext), ("motor", motor, motor_ext)):
            need = steps if ext or beta > 0 else 1
            if x.shape[1] < need:
                extra = f" with teacher_forcing {beta}" if beta > 0 and not ext else ""
                raise ValueError(f"mode {mode!r}{extra} needs {need} external {name} steps, got {x.shape[1]}")
        record = LAYERS if record == "all" else tuple(record)
        state = initial if isinstance(initial, State) else self.initial_state(initial)
        self._check_impl()
        if self.impl == "fast":
            return fast_rollout(self, state, steps, vision_ext, motor_ext, vision, motor, record, beta)
        v_in, m_in = vision[:, 0], motor[:, 0]
        vis, mot_log = [], []
        acts: dict[str, list[Tensor]] = {k: [] for k in record}
        ints: dict[str, list[Tensor]] = {k: [] for k in record}
        for t in range(steps):
            if t > 0:
                v_in = vision[:, t] if vision_ext else vis[-1]
                m_in = motor[:, t] if motor_ext else mot_log[-1].exp()
                if beta > 0 and not vision_ext:
                    v_in = (1.0 - beta) * v_in + beta * vision[:, t]
                if beta > 0 and not motor_ext:
                    m_in = (1.0 - beta) * m_in + beta * motor[:, t]
            state, v_out, m_log = self.step(state, v_in, m_in)
            vis.append(v_out)
            mot_log.append(m_log)
            for k in record:
                acts[k].append(state.v[k])
                ints[k].append(state.u[k])
        motor_log = torch.stack(mot_log, 1)  # (B, T, D, S)
        return Rollout(
            vision=torch.stack(vis, 1),  # (B, T, H, W)
            motor=motor_log.exp(),
            motor_log=motor_log,
            activations={k: torch.stack(x, 1) for k, x in acts.items()},
            internal={k: torch.stack(x, 1) for k, x in ints.items()},
            final=state,
        )

    def rollout_with_reset(
        self,
        initial: State | dict[str, Tensor],
        steps: int,
        vision: Tensor,
        motor: Tensor,
        reset_step: int,
        keep: dict[str, Tensor],
        record: tuple[str, ...] | str = (),
        teacher_forcing: float = 0.0,
        source: Tensor | None = None,
        reset: dict[str, Tensor] | None = None,
    ) -> Rollout:
        """A closed-loop rollout in which some layers are reset (or swapped) at ``reset_step``.

        Steps 0..t_r-1 (t_r = ``reset_step``) run from ``initial``; then u and v of every layer are
        multiplied by ``keep[layer]`` (B, 1, ...) of 0/1 (0: reset to u = v = 0), and steps t_r..T-1
        continue with the input the closed loop feeds at t_r ((1-β)·prediction of frame t_r + β·frame
        t_r). Gradients flow through both parts. With every ``keep`` 1 it is :meth:`rollout` in
        ``closed`` mode.

        With ``source`` (B,) of sequence indices, a layer whose ``keep`` is 0 takes the state of sequence
        ``source[b]`` at t_r instead of the neutral one, u_b := u_source[b], v_b := v_source[b]; the
        modality that pathway predicts (vision for V_S, motor for P_S kept 0) also takes that sequence's
        fed-back input at t_r, so the swapped pathway carries on another sequence's trajectory and must
        switch to its own sequence's primitive through the lateral kernels. ``reset`` (layer -> 0/1 like
        ``keep``) resets layers to u = v = 0 at the same step, after ``keep`` (a reset pathway keeps its own
        fed-back input), so that one batch can swap one pathway and reset the other.

        Args:
            initial: As in :meth:`rollout`.
            steps: Number of steps T.
            vision: Frames (B, T_ext, H, W); only ``[:, 0]`` unless ``teacher_forcing`` > 0.
            motor: Softmax codes (B, T_ext, D, S).
            reset_step: t_r, 1 <= t_r < T.
            keep: layer -> 0/1 multiplier broadcastable to (B, *layer_shape); missing layers are kept.
            record: As in :meth:`rollout`.
            teacher_forcing: β, as in :meth:`rollout`.
            source: (B,) sequence indices: swap the ``keep`` 0 layers for that sequence's instead of resetting.
            reset: layer -> 0/1 multiplier (0: u = v = 0), applied after ``keep`` (and the swap).
        """
        if not 1 <= reset_step < steps:
            raise ValueError(f"reset_step must be in [1, {steps - 1}] for {steps} steps, got {reset_step}")
        if source is not None and source.shape != (vision.shape[0],):
            raise ValueError(f"source must be (B,) = ({vision.shape[0]},) sequence indices, got {tuple(source.shape)}")
        beta = float(teacher_forcing)
        first = self.rollout(initial, reset_step, "closed", vision, motor, record, teacher_forcing=beta)

        def replaced(x: Tensor, m: Tensor) -> Tensor:
            other = x[source] if source is not None else torch.zeros_like(x)
            return x * m + other * (1.0 - m)

        u = {k: replaced(x, keep[k]) if k in keep else x for k, x in first.final.u.items()}
        v = {k: replaced(x, keep[k]) if k in keep else x for k, x in first.final.v.items()}
        for k, m in (reset or {}).items():
            u[k], v[k] = u[k] * m, v[k] * m
        v_in, m_in = first.vision[:, -1], first.motor[:, -1]  # predictions of frame t_r: (B, H, W), (B, D, S)
        if beta > 0:
            v_in = (1.0 - beta) * v_in + beta * vision[:, reset_step]
            m_in = (1.0 - beta) * m_in + beta * motor[:, reset_step]
        if source is not None:  # a swapped pathway is fed the input of the trajectory it carries on

            def input_mask(layer: str, x: Tensor) -> Tensor:  # keep is per sequence here: -> (B, 1, 1)
                m = torch.as_tensor(keep[layer], dtype=x.dtype, device=x.device).reshape(-1, 1, 1)
                return m.expand(x.shape[0], 1, 1)

            if "VS" in keep:
                v_in = replaced(v_in, input_mask("VS", v_in))
            if "PS" in keep:
                m_in = replaced(m_in, input_mask("PS", m_in))
        return self._continue(first, State(u, v), v_in, m_in, steps, vision, motor, record, beta)

    def _continue(
        self,
        first: Rollout,
        state: State,
        v_in: Tensor,
        m_in: Tensor,
        steps: int,
        vision: Tensor,
        motor: Tensor,
        record: tuple[str, ...] | str,
        beta: float,
    ) -> Rollout:
        """``first`` (t_r steps) continued in closed loop from ``state`` with first inputs ``v_in`` / ``m_in``."""
        t_r = first.vision.shape[1]
        v_ext = torch.cat([v_in.unsqueeze(1), vision[:, t_r + 1 : steps]], 1)  # (B, T - t_r, H, W)
        m_ext = torch.cat([m_in.unsqueeze(1), motor[:, t_r + 1 : steps]], 1)  # (B, T - t_r, D, S)
        second = self.rollout(state, steps - t_r, "closed", v_ext, m_ext, record, teacher_forcing=beta)
        return Rollout(
            vision=torch.cat([first.vision, second.vision], 1),
            motor=torch.cat([first.motor, second.motor], 1),
            motor_log=torch.cat([first.motor_log, second.motor_log], 1),
            activations={k: torch.cat([x, second.activations[k]], 1) for k, x in first.activations.items()},
            internal={k: torch.cat([x, second.internal[k]], 1) for k, x in first.internal.items()},
            final=second.final,
        )

    def imagine(
        self,
        initial: State | dict[str, Tensor],
        vision0: Tensor,
        motor0: Tensor,
        steps: int,
        record: tuple[str, ...] | str = (),
    ) -> Rollout:
        """Closed-loop generation (mental simulation) from the first inputs (B, H, W), (B, D, S)."""
        return self.rollout(initial, steps, "closed", vision0.unsqueeze(1), motor0.unsqueeze(1), record)

    def observe(
        self, initial: State | dict[str, Tensor], vision: Tensor, motor: Tensor, record: tuple[str, ...] | str = ()
    ) -> Rollout:
        """Open-loop generation (sensory entrainment) over all external steps."""
        return self.rollout(initial, vision.shape[1], "open", vision, motor, record)


def swap_partners(batch_size: int, shift: int = 1, device: torch.device | str | None = None) -> Tensor:
    """``source`` of :meth:`PVMDNN.rollout_with_reset` that swaps sequence b with b + ``shift`` mod B.

    With 1 <= shift < B no sequence is its own partner.
    """
    return (torch.arange(batch_size, device=device) + shift) % batch_size


def prediction_errors(rollout: Rollout, vision_target: Tensor, motor_target: Tensor) -> tuple[Tensor, Tensor]:
    """Per-sequence E_V and E_P of Eq. (6)-(7).

    E_V = Σ_t Σ_i (v̄_i^t - v_i^t)^2,  E_P = Σ_t Σ_i ȳ_i^t log(ȳ_i^t / y_i^t).

    Args:
        rollout: Predictions (B, T, H, W) and log-softmax (B, T, D, S).
        vision_target: v̄, (B, T, H, W).
        motor_target: ȳ, (B, T, D, S).

    Returns:
        (E_V, E_P), each of shape (B,).
    """
    e_v = (vision_target - rollout.vision).pow(2).flatten(1).sum(1)
    e_p = (torch.xlogy(motor_target, motor_target) - motor_target * rollout.motor_log).flatten(1).sum(1)
    return e_v, e_p


LOSS_REDUCTIONS = ("sum", "mean")


def reduce_errors(e_v: Tensor, e_p: Tensor, steps: int, pixels: int, reduction: str = "sum") -> tuple[Tensor, Tensor]:
    """E_V, E_P of :func:`prediction_errors` as the paper sums them or as the authors' release averages them.

    ``"sum"`` (Eq. (6)-(7)) returns them unchanged. ``"mean"`` (the release's ``reduce_mean``) divides E_V
    by T·H·W (the mean squared error per pixel and step) and E_P by T (the KL summed over the joints'
    softmax units, averaged over steps). Against ``"sum"`` that is E/(T·H·W) with E = E_V + (H·W)·E_P:
    the same balance as ``motor_weight`` = H·W (3072 at 48×64) under ``"sum"``, up to a constant factor.

    Args:
        e_v, e_p: Per-sequence errors (B,).
        steps: T, the number of predicted steps summed over.
        pixels: H·W.
        reduction: ``"sum"`` or ``"mean"``.
    """
    if reduction == "sum":
        return e_v, e_p
    if reduction == "mean":
        return e_v / (steps * pixels), e_p / steps
    raise ValueError(f"loss reduction must be one of {LOSS_REDUCTIONS}, got {reduction!r}")

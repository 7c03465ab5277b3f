"""Streaming ERS and sensory entrainment: one observed frame and/or joint reading at a time.

:class:`OnlineERS` runs the error regression scheme of :mod:`pvmdnn.ers` online, as a robot
imitating another would: ``reset()`` at the start of a sequence, then ``step(observation)`` once
per time step t, which returns the network's prediction of frame t+1. It holds the window of the
last W + 1 observations and ERS's loop state itself, and runs exactly the time step of the batch
:meth:`pvmdnn.ers.ErrorRegression.run` (:meth:`~pvmdnn.ers.ErrorRegression.advance`), so fed a
sequence step by step it gives the batch run's predictions. With a time budget
(``budget_ms``) it is anytime ERS: each step's window optimisation stops once the budget is
spent, after at least one update. :class:`OnlineEntrainment` is the streaming counterpart of
:func:`pvmdnn.ers.entrain`.

Time convention: the k-th call of ``step`` after ``reset`` (k = 0, 1, ...) gets frame t = k and
returns what the batch run records at index t: ``ERSResult.vision[:, t]`` / ``motor[:, t]``, the
predictions of frame t+1.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch import Tensor

from pvmdnn.ers import INFERENCE_MODE_MESSAGE, MODALITIES, ErrorRegression, ERSConfig, StateSubspace
from pvmdnn.network import PVMDNN, State


@dataclass
class OnlineStep:
    """What one online time step t returns.

    Attributes:
        vision: The predicted frame t+1, (B, H, W).
        motor: The predicted softmax proprioception of t+1, (B, D, S) (decode with :class:`~pvmdnn.codec.SoftmaxCodec`).
        internal: u of every layer (V_F, V_M, V_S, P_F, P_M, P_S) at step t (the state after the step
            that took input t), layer -> (B, *layer_shape).
        iterations: The window optimisation's Adam updates at this step, the most of any element
            (>= 1 once the window holds a frame, 0 at t = 0 and for entrainment).
        elapsed_ms: Wall time of this step's optimisation (and prediction), by the instance's clock.
        activations: v of every layer at step t, what ``ERSResult.activations`` records.
        element_iterations: The updates of each element, (B,) long (convergence-aware ERS stops
            elements one by one).
        window_error: w_V E_V + w_P E_P over the window after optimisation, (B,); ``None`` at t = 0
            and for entrainment.
    """

    vision: Tensor
    motor: Tensor
    internal: dict[str, Tensor]
    iterations: int
    elapsed_ms: float
    activations: dict[str, Tensor] = field(default_factory=dict)
    element_iterations: Tensor | None = None
    window_error: Tensor | None = None


class _Stream:
    """Shared input handling of the online runners: batch size, shapes, the first step."""

    def __init__(self, network: PVMDNN, needs: tuple[bool, bool]) -> None:
        self.network = network
        self.needs = needs  # (vision, motor): whether step() needs the modality after t = 0
        self.reset()

    def reset(self, batch_size: int = 1) -> None:
        """Start a new sequence of ``batch_size`` parallel streams; the next step is t = 0."""
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size must be an integer >= 1, got {batch_size!r}")
        self.batch_size = batch_size
        self.t = 0

    def _inputs(self, vision: Tensor | None, motor: Tensor | None) -> tuple[Tensor, Tensor]:
        """The observation as (B, H, W), (B, D, S) on the network's device and dtype; zeros for an unobserved one."""
        net = self.network
        ref = next(net.parameters())
        shapes = {"vision": net.image_size, "motor": (net.num_joints, net.softmax_units)}
        out = []
        for (name, x), needed in zip((("vision", vision), ("motor", motor)), self.needs):
            want = (self.batch_size, *shapes[name])
            if x is None:
                if self.t == 0:
                    raise ValueError(
                        f"step() at t = 0 needs both modalities (frame 0, the home position, is read for both, as "
                        f"in the batch run): pass {name} of shape {want}"
                    )
                if needed:
                    raise ValueError(f"step() needs {name} of shape {want} at every step in this condition")
                x = ref.new_zeros(want)  # never read: the unobserved modality's input is the network's prediction
            elif tuple(x.shape) != want:
                raise ValueError(f"{name} must be {want} (the batch size of reset()), got {tuple(x.shape)}")
            out.append(x.detach().to(device=ref.device, dtype=ref.dtype))
        return out[0], out[1]


class OnlineERS(_Stream):
    """ERS (Section II.F) one time step at a time, with an optional per-step time budget (anytime ERS).

    Args:
        network: The trained network; its weights are frozen during each step and never modified.
        config: The ERS settings (every :class:`~pvmdnn.ers.ERSConfig` option of the batch run;
            ``config.modality`` is ignored in favour of ``modality``).
        modality: The condition: ``"vision"`` (E_V minimised; the joints are not observed after
            frame 0), ``"motor"`` (E_P) or ``"both"``.
        subspace: The training primitives' state subspace / runs, where ``config`` needs them
            (``subspace``, ``subspace_prior``, ``proposals``), as for :class:`~pvmdnn.ers.ErrorRegression`.
        budget_ms: The most wall time of one step's window optimisation, in ms; ``None``: ``config.budget_ms``
            (default none: the plain ERS, ``config.iterations`` updates).
        clock: Seconds (injectable: a fake clock makes the budget independent of the machine).

    Example::

        online = OnlineERS(net, model.ers_config, "vision", budget_ms=50)
        online.reset()
        out = online.step(vision=frame0, motor=home)  # t = 0: both modalities (the home position)
        for frame in frames:                           # later: the observed modality only
            out = online.step(vision=frame)            # out.motor: the predicted joints of the next step
    """

    def __init__(
        self,
        network: PVMDNN,
        config: ERSConfig,
        modality: str = "vision",
        subspace: StateSubspace | None = None,
        budget_ms: float | None = None,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        if modality not in MODALITIES:
            raise ValueError(f"OnlineERS modality must be one of {MODALITIES}, got {modality!r}")
        if budget_ms is not None:
            config = config.replace(budget_ms=budget_ms)  # checked by ERSConfig
        self.ers = ErrorRegression(network, config, subspace, clock)
        self.config = self.ers.config
        self.modality = modality
        self.clock = clock
        w_v, w_p = self.config.modality_weights(modality)
        every = self.config.unobserved_first_input == "observation"  # reads the unobserved frame s too
        super().__init__(network, (w_v > 0 or every, w_p > 0 or every))

    def reset(self, batch_size: int = 1) -> None:
        """Start a new sequence (the window and Adam's moments are dropped); the next step is t = 0."""
        super().reset(batch_size)
        self._carry = None
        self._frames_v: list[Tensor] = []  # the last W + 1 observations, each (B, H, W)
        self._frames_m: list[Tensor] = []

    def step(self, vision: Tensor | None = None, motor: Tensor | None = None) -> OnlineStep:
        """ERS time step t: observe frame t, optimise the window, predict frame t+1.

        Args:
            vision: The observed frame t, (B, H, W); may be ``None`` after t = 0 where vision is not observed.
            motor: The observed softmax code of the joints at t, (B, D, S); likewise.

        Returns:
            :class:`OnlineStep`, equal to the batch run's entry t.

        Raises:
            RuntimeError: Under ``torch.inference_mode()``.
            ValueError: For a missing or misshapen observation.
            ERSDivergenceError: If the loss, U_{t-W} or the predictions become NaN/inf.
        """
        if torch.is_inference_mode_enabled():
            raise RuntimeError(INFERENCE_MODE_MESSAGE)
        v, m = self._inputs(vision, motor)
        ers, t = self.ers, self.t
        began = self.clock()
        if self._carry is None:
            w = ers.modality_weights(self.modality, self.batch_size, v)  # (B, 2)
            self._carry = ers.begin(v, m, w)
        keep = self.config.window + 1  # frames s..t, s = max(0, t - W)
        self._frames_v = [*self._frames_v, v][-keep:]
        self._frames_m = [*self._frames_m, m][-keep:]
        net = self.network
        frozen = [(p, p.requires_grad) for p in net.weights()]
        try:
            for p, _ in frozen:
                p.requires_grad_(False)
            with torch.enable_grad():
                o = ers.advance(self._carry, t, torch.stack(self._frames_v, 1), torch.stack(self._frames_m, 1))
        finally:
            for p, flag in frozen:
                p.requires_grad_(flag)
        self.t += 1
        r = o.rollout
        return OnlineStep(
            vision=r.vision[:, -1],
            motor=r.motor[:, -1],
            internal={k: x[:, -1] for k, x in r.internal.items()},
            iterations=int(o.iterations.max()),
            elapsed_ms=(self.clock() - began) * 1000.0,
            activations={k: x[:, -1] for k, x in r.activations.items()},
            element_iterations=o.iterations,
            window_error=o.window_error if t > 0 else None,
        )


class OnlineEntrainment(_Stream):
    """Sensory entrainment (IV.B) one time step at a time, the streaming :func:`pvmdnn.ers.entrain`.

    From the neutral states u = 0, the external modality's observation is fed at every step and the
    other modality runs in closed loop (its frame 0 from the observation, then the network's own
    prediction).

    Args:
        network: The trained network.
        modality: The external modality, ``"vision"`` or ``"motor"``.
    """

    def __init__(self, network: PVMDNN, modality: str = "vision") -> None:
        if modality not in ("vision", "motor"):
            raise ValueError(f"entrainment modality must be 'vision' or 'motor', got {modality!r}")
        self.modality = modality
        super().__init__(network, (modality == "vision", modality == "motor"))

    def reset(self, batch_size: int = 1) -> None:
        """Start a new sequence from the neutral states; the next step is t = 0."""
        super().reset(batch_size)
        self._state: State | None = None
        self._last: tuple[Tensor, Tensor] | None = None  # the previous step's predictions (vision, motor)

    def step(self, vision: Tensor | None = None, motor: Tensor | None = None) -> OnlineStep:
        """Entrainment time step t: take frame t of the external modality, predict frame t+1.

        Args:
            vision: The observed frame t, (B, H, W) (needed at t = 0, and every step for visual entrainment).
            motor: The observed softmax code at t, (B, D, S) (likewise for proprioceptive entrainment).

        Returns:
            :class:`OnlineStep` (``iterations`` 0), equal to ``entrain``'s entry t.
        """
        v, m = self._inputs(vision, motor)
        net = self.network
        began = time.perf_counter()
        if self._state is None:
            self._state = net.initial_state(net.neutral_initial_internal(self.batch_size))
        elif self.modality == "vision":
            m = self._last[1]  # closed loop: the network's own prediction of this frame
        else:
            v = self._last[0]
        with torch.no_grad():
            r = net.rollout(self._state, 1, "open", v.unsqueeze(1), m.unsqueeze(1), record="all")
        self._state = r.final
        self._last = (r.vision[:, 0], r.motor_log[:, 0].exp())
        self.t += 1
        return OnlineStep(
            vision=r.vision[:, 0],
            motor=r.motor[:, 0],
            internal={k: x[:, 0] for k, x in r.internal.items()},
            iterations=0,
            elapsed_ms=(time.perf_counter() - began) * 1000.0,
            activations={k: x[:, 0] for k, x in r.activations.items()},
            element_iterations=torch.zeros(self.batch_size, dtype=torch.long, device=v.device),
        )

"""Error regression scheme (ERS, Section II.F) and the sensory-entrainment baselines (IV.B).

ERS infers the intention behind observed visuo-proprioceptive patterns by minimising the
prediction error in a sliding temporal window of the immediate past, updating only the
window's initial internal states U_{t-W} while the kernels, weights and biases stay fixed.

Time convention (the same as :meth:`pvmdnn.network.PVMDNN.rollout`): a sequence has frames
0..T-1 and network step t takes input t and predicts frame t+1. At ERS time step t the frames
0..t have been observed. The window starts at s = max(0, t - W) and holds n = t - s steps:

    U_s  --step s (input V^s, P^s)-->  prediction of frame s+1
         --step s+1 (own prediction)-->  ...  --step t-1-->  prediction of frame t

The window's error is the weighted sum

    E = w_V E_V + w_P E_P,   E_V = Σ_{τ=s+1..t} Σ_i (V̄_i^τ - V_i^τ)^2,
                             E_P = Σ_{τ=s+1..t} Σ_i P̄_i^τ log(P̄_i^τ / P_i^τ)     (Eq. (6)-(7))

(w_V, w_P) = (1, 0) for visual PE minimisation, (0, 1) for proprioceptive, (1, 1) for both.
Its gradient with respect to U_s (the u of all six context layers V_F, V_M, V_S, P_F, P_M,
P_S) drives ``iterations`` Adam updates of U_s. The optimised closed-loop rollout is then run
one step further (step t, input = its own prediction of frame t) to emit the one-step-ahead
prediction of frame t+1, and the window slides: once t >= W the next window starts at s+1,
warm-started from the optimised trajectory's state after step s ("the second window step").
While t < W the window starts at the sequence start, from neutral states u = 0 that are
optimised as well.

Design choices (documented deviations / specifics):

* Activations of the window start: at the sequence start (s = 0), as for the learned initial
  states (:meth:`pvmdnn.network.PVMDNN.initial_state`: v = tanh(U_0) under the paper's dynamics). For s > 0 the window
  starts at a state *inside* a trajectory, whose activations are the context activations
  v = 1.7159 tanh(2u/3); with ``window_start_activation="context"`` (default) they are derived
  that way, so a warm-started window reproduces the trajectory it came from exactly. Set
  ``"tanh"`` to always use tanh(u).
* First input of the window: frame s of the observation for the modalities whose error is
  minimised (w > 0). For a modality whose error is *not* minimised (e.g. proprioception in the
  visual condition) the observation is, in the paper's setting, unavailable: with
  ``unobserved_first_input="prediction"`` (default) the window then starts from the network's
  own prediction of frame s taken from the previous optimised trajectory (exactly what the
  closed loop fed at that step), so nothing of the unobserved modality leaks in after frame 0.
  Frame 0 (the home position, shared by all primitives) is always taken from the observation.
  ``"observation"`` feeds the observed frame s for both modalities.

Every option beyond the paper is a key of ``ERSConfig.extensions`` (:mod:`pvmdnn.ers.config`), off by
default; the subspace, intention and proposal code lives in :mod:`pvmdnn.ers.repertoire`, which this loop calls:

* Optional, not in the paper (``extensions.subspace``): a layer's U_s can be moved only along the
  leading principal directions of its states in the training primitives' closed-loop runs
  (:class:`StateSubspace`), Adam updating the coordinates along them instead of the units:
  U_s = U_s^warm + Σ_j z_j scale σ_j e_j; ``extensions.subspace_prior`` adds a penalty pulling U_s
  towards the nearest of those training states.
* Optional, not in the paper (``extensions.start_intentions``): the windows at the sequence start
  can start from a softmax-weighted mean of the learned intentions (the training sequences'
  initial states) instead of the neutral u = 0, the weights' logits optimised with U_0.
* Optional, not in the paper (``extensions.proposals``): before its Adam updates a sliding window
  (s > 0) can jump to a state along the training primitives' closed-loop runs, where that state
  explains the window's observations better than the warm start (:func:`pvmdnn.ers.repertoire.propose`);
  none while the window is as long as those runs.
* Optional, not in the paper (``extensions.stop_error``, ``stop_improvement``): convergence-aware ERS stops
  an element's updates once its window error is low enough or no longer improves (at least one update,
  ``iterations`` the most); a stopped element is frozen (:class:`ElementAdam`) and left out of the
  window's later rollouts. ``ERSResult.iterations`` records the updates run.
* Optional, not in the paper (``extensions.budget_ms``): anytime ERS runs no update that would overrun the time
  step's wall-time budget, predicting an update's cost by the slowest one measured in that step (the first
  update always runs), by an injectable clock.
* :meth:`ErrorRegression.begin` / :meth:`ErrorRegression.advance` are one time step of the loop, shared by
  :meth:`ErrorRegression.run` and the streaming :class:`pvmdnn.online_ers.OnlineERS`.
* Losses are summed over the batch and Adam is element-wise, so batch elements are
  independent: a batch gives the same result as running its elements one by one (up to
  floating-point summation order), and several conditions can run in one batch via
  per-element modality weights.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields
from typing import Literal

import torch
from torch import Tensor

import pvmdnn.ers.repertoire as repertoire
from pvmdnn.ers.config import PREFIX, ERSConfig, check_inputs, condition_names
from pvmdnn.ers.repertoire import IntentionMixture, StateSubspace, SubspaceCoordinates
from pvmdnn.network import LAYERS, PVMDNN, Rollout, State, context_activation, prediction_errors

DEFAULT_RECORD: tuple[str, ...] = ("VS", "PS", "PF")
INFERENCE_MODE_MESSAGE = (
    "ERS back-propagates the prediction error and needs autograd, but torch.inference_mode() is "
    "enabled; run it outside inference mode (with Lightning: use Trainer(inference_mode=False))."
)


class ERSDivergenceError(RuntimeError):
    """The window's loss, internal states or predictions became NaN/inf during ERS.

    Attributes:
        step: The ERS time step t at which it was detected.
    """

    def __init__(self, step: int, message: str) -> None:
        super().__init__(message)
        self.step = step


@dataclass
class ERSResult:
    """Per-time-step output of ERS (or of an entrainment baseline), over t = 0..T'-1.

    Entry t of every per-step field belongs to ERS time step t, at which frames 0..t were
    observed; ``vision[:, t]`` / ``motor[:, t]`` are the one-step-ahead predictions of
    frame t+1.

    Attributes:
        vision: Predictions of frame t+1, (B, T', H, W).
        motor: Softmax predictions of frame t+1, (B, T', D, S).
        vision_error: E_V of the prediction at t against the observed frame t+1, (B, T');
            NaN where frame t+1 is not in the input.
        motor_error: E_P (KL) of the prediction at t against frame t+1, (B, T'); NaN likewise.
        activations: layer -> v at time step t along the optimised trajectory (the state after
            the step that takes input t and predicts frame t+1), (B, T', *layer_shape).
        weights: (w_V, w_P) per batch element, (B, 2).
        window_error: w_V E_V + w_P E_P over the window after optimisation, (B, T') (0 at t=0,
            where the window is empty). ``None`` for entrainment.
        window_error_initial: The same error before this step's first update (from the
            warm-started U_{t-W}), (B, T'). ``None`` for entrainment.
        window_vision_error: Unweighted E_V over the window after optimisation, (B, T').
        window_motor_error: Unweighted E_P over the window after optimisation, (B, T').
        window_start: The window start s of each step, (T',) long. ``None`` for entrainment.
        final_window_initial: The optimised U_s of the last window, layer -> (B, *shape).
        proposal_accepted: Where the window jumped to a state of the repertoire
            (``extensions.proposals``), (B, T') bool; ``None`` for entrainment.
        iterations: The Adam updates of each step's window, (B, T') long: ``ERSConfig.iterations``,
            or fewer where convergence-aware ERS stopped an element or the time budget ran out;
            0 at t = 0, where the window is empty. ``None`` for entrainment.
    """

    vision: Tensor
    motor: Tensor
    vision_error: Tensor
    motor_error: Tensor
    activations: dict[str, Tensor] = field(default_factory=dict)
    weights: Tensor | None = None
    window_error: Tensor | None = None
    window_error_initial: Tensor | None = None
    window_vision_error: Tensor | None = None
    window_motor_error: Tensor | None = None
    window_start: Tensor | None = None
    final_window_initial: dict[str, Tensor] | None = None
    proposal_accepted: Tensor | None = None
    iterations: Tensor | None = None

    def select(self, index: int | slice | Tensor) -> ERSResult:
        """The result of a subset of the batch (e.g. one condition of a mixed batch)."""
        if isinstance(index, int):
            raise ValueError("select() keeps the batch dimension: pass a slice or an index tensor")
        out = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "window_start" or value is None:
                out[f.name] = value
            elif isinstance(value, dict):
                out[f.name] = {k: x[index] for k, x in value.items()}
            else:
                out[f.name] = value[index]
        return ERSResult(**out)


class ElementAdam:
    """Adam over batched leaves (dim 0: batch element b) whose elements can be frozen one by one.

    For convergence-aware ERS (``extensions.stop_error``, ``stop_improvement``). Every leaf keeps a step
    count per element, so an element frozen while others go on continues, under ``extensions.keep_moments``,
    exactly as if it had run alone. An update of every element is :class:`torch.optim.Adam`'s (its
    single-tensor path, the CPU default) element for element; a frozen element's state and moments stay
    as they are.

    Args:
        params: Leaves, each (B, ...).
        lr: Learning rate.
        betas: (β1, β2).
        eps: Adam's ε.
    """

    def __init__(self, params: Sequence[Tensor], lr: float, betas: tuple[float, float], eps: float = 1e-8) -> None:
        self.params = list(params)
        self.lr, self.betas, self.eps = float(lr), tuple(betas), float(eps)
        self.state: list[dict[str, Tensor]] = [{} for _ in self.params]

    def zero_grad(self, set_to_none: bool = True) -> None:
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self, active: Tensor | None = None) -> None:
        """One update of the elements where ``active`` (B,) bool is set (every element if ``None``).

        Leaves without a gradient are skipped, as by :class:`torch.optim.Adam`.
        """
        beta1, beta2 = self.betas
        for p, state in zip(self.params, self.state):
            if p.grad is None:
                continue
            grad = p.grad
            if not state:
                state["step"] = torch.zeros(p.shape[0], dtype=torch.float64)  # per element, on the CPU
                state["exp_avg"] = torch.zeros_like(p)
                state["exp_avg_sq"] = torch.zeros_like(p)
            exp_avg, exp_avg_sq, steps = state["exp_avg"], state["exp_avg_sq"], state["step"]
            on = torch.ones(p.shape[0], dtype=torch.bool) if active is None else active.cpu()
            if not bool(on.any()):
                continue
            steps[on] += 1
            shape = (-1,) + (1,) * (p.dim() - 1)
            if bool(on.all()):
                exp_avg.lerp_(grad, 1 - beta1)
                exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
            else:
                rows = on.to(p.device).view(shape)
                exp_avg.copy_(torch.where(rows, exp_avg.lerp(grad, 1 - beta1), exp_avg))
                exp_avg_sq.copy_(
                    torch.where(rows, exp_avg_sq.mul(beta2).addcmul_(grad, grad, value=1 - beta2), exp_avg_sq)
                )
            for count in steps[on].unique().tolist():  # one group of elements per step count
                group = on & (steps == count)
                step_size = self.lr / (1 - beta1**count)
                denom = (exp_avg_sq.sqrt() / (1 - beta2**count) ** 0.5).add_(self.eps)
                if bool(group.all()):
                    p.addcdiv_(exp_avg, denom, value=-step_size)
                else:
                    p.copy_(torch.where(group.to(p.device).view(shape), p.addcdiv(exp_avg, denom, value=-step_size), p))


@dataclass
class _Carry:
    """What ERS carries from one time step to the next (the loop state of :meth:`ErrorRegression.run`).

    Built by :meth:`ErrorRegression.begin`, advanced by :meth:`ErrorRegression.advance`.
    """

    w: Tensor  # (w_V, w_P) per element, (B, 2)
    params: dict[str, Tensor]  # the leaves U_s, layer -> (B, *shape)
    coords: dict[str, SubspaceCoordinates]
    mixture: IntentionMixture | None
    grad_masks: dict[str, Tensor]
    start_masks: dict[str, Tensor]
    restart: dict[str, Tensor]
    observed: Tensor  # (B, 2, 1, 1) bool
    kept_first: Tensor  # (B, 2, 1, 1) bool: the first inputs a proposal keeps
    proposing: Tensor | None  # (B,) bool, or None without ERSConfig.proposals
    first_v: Tensor  # the window's first inputs, (B, H, W)
    first_m: Tensor  # (B, D, S)
    start: int = 0
    optimizer: torch.optim.Optimizer | ElementAdam | None = None
    prev: Rollout | None = None  # the previous step's optimised trajectory


@dataclass
class _StepOutput:
    """One ERS time step: the optimised window continued one step, and what the result records of it."""

    rollout: Rollout  # n + 1 steps, every layer recorded: entry n predicts frame t+1
    u_s: dict[str, Tensor]  # the optimised U_s in full
    window_error: Tensor  # (B,), 0 for an empty window
    window_error_initial: Tensor
    window_vision_error: Tensor
    window_motor_error: Tensor
    jumped: Tensor  # (B,) bool
    iterations: Tensor  # (B,) long


ProgressFn = Callable[[int, int, Tensor], None]


def _one_step_errors(vision_pred: Tensor, motor_log: Tensor, vision: Tensor, motor: Tensor) -> tuple[Tensor, Tensor]:
    """E_V, E_P of predictions (B, T', ...) of frames 1..T' against the observations (B, T, ...).

    Returns two (B, T') tensors, NaN where frame t+1 is beyond the observation.
    """
    b, steps = vision_pred.shape[:2]
    have = min(steps, vision.shape[1] - 1)
    e_v = vision_pred.new_full((b, steps), math.nan)
    e_p = vision_pred.new_full((b, steps), math.nan)
    if have > 0:
        tv, tm = vision[:, 1 : have + 1], motor[:, 1 : have + 1]
        e_v[:, :have] = (tv - vision_pred[:, :have]).pow(2).flatten(2).sum(2)
        e_p[:, :have] = (torch.xlogy(tm, tm) - tm * motor_log[:, :have]).flatten(2).sum(2)
    return e_v, e_p


class ErrorRegression:
    """Online inference of the internal states U_{t-W} by minimising windowed prediction error.

    Args:
        network: A trained :class:`~pvmdnn.network.PVMDNN`; its weights are frozen during
            :meth:`run` (``requires_grad`` is switched off and restored afterwards) and never
            modified.
        config: :class:`ERSConfig`.
        subspace: The principal directions for the config's ``subspace`` (e.g.
            :meth:`StateSubspace.from_network` on the training sequences); required when the
            config names a subspace, ignored otherwise.
        clock: Seconds, for ``config.budget_ms`` (injectable, e.g. a fake clock in tests).

    Raises:
        ValueError: If the config's ``subspace`` names layers or more components than ``subspace`` holds.
    """

    def __init__(
        self,
        network: PVMDNN,
        config: ERSConfig | None = None,
        subspace: StateSubspace | None = None,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        self.network = network
        self.config = config or ERSConfig()
        self.subspace = subspace
        self.clock = clock
        need = self.config.subspace_components
        if need:
            if subspace is None:
                raise ValueError(
                    f"{PREFIX}.extensions subspace {need} needs the training primitives' state subspace: pass "
                    "subspace=StateSubspace.from_network(network, train_vision, train_motor, "
                    "config.subspace_components) to ErrorRegression"
                )
            have = {k: d.shape[1] for k, d in subspace.directions.items()}
            short = {k: n for k, n in need.items() if have.get(k, 0) < n}
            if short:
                raise ValueError(
                    f"{PREFIX}.extensions subspace asks for {short} components; the StateSubspace holds {have}"
                )
            if self.config.subspace_prior > 0:
                missing = [k for k in need if subspace.states is None or k not in subspace.states]
                if missing:
                    raise ValueError(
                        f"{PREFIX}.extensions.subspace_prior needs the training states of {missing}; "
                        "the StateSubspace holds none "
                        "(make it with StateSubspace.from_states or from_network)"
                    )
        if self.config.uses_proposals and (subspace is None or subspace.runs is None):
            raise ValueError(
                f"{PREFIX}.extensions proposals need the training primitives' closed-loop runs: pass "
                "subspace=StateSubspace.from_network(network, train_vision, train_motor, "
                "config.subspace_components, keep_runs=True) to ErrorRegression"
            )

    # ------------------------------------------------------------------ helpers
    def modality_weights(self, modality: str | Sequence[str] | Tensor | None, batch_size: int, like: Tensor) -> Tensor:
        """Per-element (w_V, w_P), (B, 2), from a name, one name per element, or a (B, 2) tensor."""
        cfg = self.config
        if modality is None:
            modality = cfg.modality
        if isinstance(modality, str):
            w = like.new_tensor([cfg.modality_weights(modality)]).expand(batch_size, 2)
        elif isinstance(modality, Tensor):
            w = modality.to(dtype=like.dtype, device=like.device)
            if w.shape == (2,):
                w = w.expand(batch_size, 2)
            if w.shape != (batch_size, 2):
                raise ValueError(
                    f"modality weights must have shape ({batch_size}, 2) = (w_V, w_P) per element, got {tuple(w.shape)}"
                )
            if not (torch.isfinite(w).all() and (w >= 0).all()):
                raise ValueError(f"modality weights must be finite and >= 0, got {w.tolist()}")
        else:
            names = list(modality)
            if len(names) != batch_size:
                raise ValueError(f"got {len(names)} modalities for a batch of {batch_size}")
            w = like.new_tensor([cfg.modality_weights(m) for m in names])
        return w.contiguous()

    def layer_masks(self, w: Tensor, params: dict[str, Tensor], at_start: bool = False) -> dict[str, Tensor]:
        """layer -> (B, 1, ...) 0/1: whether element b's condition optimises the layer (see ``extensions.layers``).

        Only the optimised layers that some element does not optimise; empty when one list of layers
        serves every condition (at the start too). ``at_start``: for a window that starts at s = 0
        (``extensions.start_layers``).
        """
        optimised = set(self.config.optimised_layers)
        masks = self.optimised_masks(w, params, at_start)
        return {k: m for k, m in masks.items() if k in optimised and not bool(m.all())}

    def optimised_masks(self, w: Tensor, params: dict[str, Tensor], at_start: bool = False) -> dict[str, Tensor]:
        """layer -> (B, 1, ...) 0/1: whether element b's condition optimises the layer, for every layer.

        An element's condition follows from its (w_V, w_P): vision only, proprioception only, or both.
        ``at_start``: for a window that starts at s = 0 (``extensions.start_layers``).
        """
        cfg = self.config
        names = self.condition_names(w)
        chosen = cfg.start_layers_for if at_start else cfg.layers_for
        return {
            k: w.new_tensor([float(k in chosen(m)) for m in names]).view(-1, *([1] * (x.dim() - 1)))
            for k, x in params.items()
        }

    condition_names = staticmethod(condition_names)

    def restart_masks(self, w: Tensor, params: dict[str, Tensor]) -> dict[str, Tensor]:
        """layer -> (B, 1, ...) 0/1, 0 where element b's window restarts the layer from u = 0.

        A layer restarts where the element's condition does not optimise it and its
        ``extensions.unoptimised_start`` is ``"neutral"``; only layers that some element restarts.
        """
        neutral = w.new_tensor([float(self.config.start_for(m) == "neutral") for m in self.condition_names(w)])
        out = {}
        for k, m in self.optimised_masks(w, params).items():
            keep = 1.0 - (1.0 - m) * neutral.view_as(m)
            if not bool(keep.all()):
                out[k] = keep
        return out

    def _window_state(self, u: dict[str, Tensor], start: int) -> State:
        """The window's initial State from U_s (see the module docstring for the activations)."""
        if start == 0:
            return self.network.initial_state(u)
        if self.config.window_start_activation == "tanh":
            return State.from_internal(u)
        return State(dict(u), {k: context_activation(x) for k, x in u.items()})

    @staticmethod
    def _window_error(r: Rollout, n: int, target_v: Tensor, target_m: Tensor, w: Tensor) -> Tensor:
        """E = w_V E_V + w_P E_P per element, (B,), of the first n predictions of ``r``.

        The targets must already be cleaned (zeros for a modality of weight 0), so that an
        unused, unobserved modality may hold anything (even NaN) without reaching the gradient.
        """
        window = Rollout(r.vision[:, :n], r.motor[:, :n], r.motor_log[:, :n])
        e_v, e_p = prediction_errors(window, target_v, target_m)
        return w[:, 0] * e_v + w[:, 1] * e_p

    # ------------------------------------------------------------------ ERS
    def run(
        self,
        vision: Tensor,
        motor: Tensor,
        steps: int | None = None,
        modality: str | Sequence[str] | Tensor | None = None,
        record: tuple[str, ...] | str = DEFAULT_RECORD,
        progress: ProgressFn | None = None,
    ) -> ERSResult:
        """Run ERS over the observed sequences.

        Args:
            vision: Observed frames V̄, (B, T, H, W).
            motor: Observed softmax codes P̄, (B, T, D, S).
            steps: Number of ERS time steps T' (t = 0..T'-1), 1 <= T' <= T; default T (the last
                prediction, of frame T, has no observation to compare with).
            modality: Condition(s): a name (``"vision"``, ``"motor"``, ``"both"``), one name per
                batch element, or a (B, 2) tensor of (w_V, w_P) per element (a row of zeros is a
                pure closed-loop control without minimisation); default ``config.modality``.
            record: Layers whose activations to return (``"all"`` for every layer).
            progress: Called as ``progress(t, T', window_error (B,))`` after every time step.

        Returns:
            :class:`ERSResult`.

        Raises:
            RuntimeError: If called under ``torch.inference_mode()``.
            ERSDivergenceError: If the loss, U_{t-W} or the predictions become NaN/inf.
        """
        if torch.is_inference_mode_enabled():
            raise RuntimeError(INFERENCE_MODE_MESSAGE)
        net = self.network
        batch, length = check_inputs(net, vision, motor)
        steps = length if steps is None else int(steps)
        if not 1 <= steps <= length:
            raise ValueError(f"steps must be in [1, {length}] for sequences of {length} frames, got {steps}")
        record = LAYERS if record == "all" else tuple(record)
        unknown = [k for k in record if k not in LAYERS]
        if unknown:
            raise ValueError(f"unknown layers to record {unknown}; expected some of {LAYERS}")
        vision, motor = vision.detach(), motor.detach()
        w = self.modality_weights(modality, batch, vision)  # (B, 2)
        frozen = [(p, p.requires_grad) for p in net.weights()]
        try:
            for p, _ in frozen:
                p.requires_grad_(False)
            with torch.enable_grad():
                return self._run(vision, motor, steps, w, record, progress)
        finally:
            for p, flag in frozen:
                p.requires_grad_(flag)

    def optimise_window(
        self,
        params: dict[str, Tensor],
        optimizer: torch.optim.Optimizer | ElementAdam,
        start: int,
        vision_in: Tensor,
        motor_in: Tensor,
        target_v: Tensor,
        target_m: Tensor,
        w: Tensor,
        step: int = -1,
        grad_masks: dict[str, Tensor] | None = None,
        coords: dict[str, SubspaceCoordinates] | None = None,
        mixture: IntentionMixture | None = None,
        started: float | None = None,
    ) -> tuple[Tensor, Tensor]:
        """Up to ``config.iterations`` Adam updates of the window's initial states U_s (in place).

        Every element gets ``config.iterations`` updates unless convergence-aware ERS stops it earlier
        (``extensions.stop_error``, ``stop_improvement``: the test runs on the window error E^(i) of the
        states before update i, for i >= 1, so at least one update runs; a stopped element is frozen and
        left out of the later rollouts) or the next update would overrun the time budget
        (``extensions.budget_ms``, a deadline from ``started``: after each update, the updates stop where the time
        spent plus the slowest update so far exceeds it; the first update always runs; every element stops).

        Args:
            params: Leaf tensors U_s, layer -> (B, *shape), requiring grad, owned by ``optimizer``.
            optimizer: The Adam over ``params``; an :class:`ElementAdam` where elements may stop early.
            start: Window start s (s = 0 derives the activations as tanh(U_0)).
            vision_in: First visual input, (B, 1, H, W).
            motor_in: First proprioceptive input, (B, 1, D, S).
            target_v: Cleaned visual targets of frames s+1..t, (B, n, H, W), n >= 1.
            target_m: Cleaned proprioceptive targets, (B, n, D, S).
            w: (w_V, w_P) per element, (B, 2).
            step: The ERS time step t, for error messages.
            grad_masks: layer -> 0/1 per element, (B, 1, ...): elements whose condition does not
                optimise that layer get a zero gradient (and so, from zero moments, no Adam step).
            coords: layer -> :class:`SubspaceCoordinates` (owned by ``optimizer`` too) for the layers
                moved within their subspace; their result is folded into ``params`` and z reset to 0.
            mixture: The weights over the learned intentions (owned by ``optimizer`` too), for a
                window at the sequence start (``extensions.start_intentions``); they stay apart from
                ``params``, which hold U_0^free.
            started: The clock's reading when the time step began, for ``extensions.budget_ms``
                (default: now).

        Returns:
            The window error E before the first update, (B,), and the updates each element ran, (B,) long.
        """
        net, cfg = self.network, self.config
        batch, n = target_v.shape[:2]
        before = target_v.new_zeros(batch)
        count = torch.zeros(batch, dtype=torch.long, device=target_v.device)
        coords = coords or {}
        base = {k: params[k].detach().clone() for k in coords}  # U_s^warm
        stopping = cfg.stops_early
        active = torch.ones(batch, dtype=torch.bool, device=target_v.device)  # elements still updated
        if stopping:
            if not isinstance(optimizer, ElementAdam):
                raise TypeError(
                    f"{PREFIX}.extensions stop_error / stop_improvement freeze elements one by one: "
                    "pass an ElementAdam "
                    f"(ErrorRegression.make_optimizer), not {type(optimizer).__name__}"
                )
            names = self.condition_names(w)
            floor = w.new_tensor([cfg.stop_error_for(m) for m in names]) * n  # E < floor: E / n < stop_error
            rel = w.new_tensor([cfg.stop_improvement_for(m) for m in names])  # (B,)
            history = target_v.new_full((cfg.iterations, batch), math.inf)  # E^(i) per element
        if cfg.budget_ms is not None:
            if started is None:
                started = self.clock()
            last, slowest = self.clock(), 0.0  # the clock before the next update; the slowest update so far (s)
        for i in range(cfg.iterations):
            optimizer.zero_grad(set_to_none=True)
            u = repertoire.start_states(params, base, coords, mixture)
            idx = None if not stopping or bool(active.all()) else active.nonzero().flatten()  # (A,)
            if idx is None:
                r = net.rollout(self._window_state(u, start), n, "closed", vision_in, motor_in)
                e = self._window_error(r, n, target_v, target_m, w)
            else:  # only the elements still updated: (A, ...)
                state = self._window_state({k: x[idx] for k, x in u.items()}, start)
                r = net.rollout(state, n, "closed", vision_in[idx], motor_in[idx])
                e = self._window_error(r, n, target_v[idx], target_m[idx], w[idx])
            if i == 0:
                before = e.detach()
            keep = None  # which of the rolled-out elements go on, where some stop now
            if stopping:
                e_all = e.detach() if idx is None else e.new_full((batch,), math.inf).index_copy(0, idx, e.detach())
                history[i] = e_all
                if i > 0:
                    done = (floor > 0) & (e_all < floor)  # (a summed KL can round below 0)
                    if i >= cfg.stop_patience:
                        old = history[i - cfg.stop_patience]
                        done |= (rel > 0) & (old - e_all <= rel * old)
                    done &= active
                    if bool(done.any()):
                        active = active & ~done
                        if not bool(active.any()):
                            break
                        keep = ~done if idx is None else ~done[idx]
            loss = e.sum() if keep is None else e[keep].sum()  # summed over the batch: per-element gradients
            if cfg.subspace_prior > 0 and coords:
                penalty = repertoire.nearest_state_penalty(u, coords)  # (B,)
                loss = loss + cfg.subspace_prior * (penalty.sum() if bool(active.all()) else penalty[active].sum())
            loss.backward()
            if grad_masks:
                for k, m in grad_masks.items():
                    if params[k].grad is not None:
                        params[k].grad.mul_(m)
            for k, c in coords.items():
                keep_z = c.columns if not grad_masks or k not in grad_masks else c.columns * grad_masks[k].view(-1, 1)
                c.z.grad.mul_(keep_z)
            try:
                if stopping:
                    optimizer.step(active)
                else:
                    optimizer.step()
            except RuntimeError as exc:  # e.g. lr / (1 - β1^k) overflowing float32
                raise ERSDivergenceError(
                    step,
                    f"ERS diverged at time step t={step} (window start s={start}), iteration {i}: "
                    f"the Adam update failed ({exc}); lower {PREFIX}.lr (now {cfg.lr})",
                ) from exc
            count += active.long()
            if cfg.budget_ms is not None:  # anytime ERS: no update that the slowest one so far says would overrun
                now = self.clock()
                slowest, last = max(slowest, now - last), now
                if (now - started + slowest) * 1000.0 > cfg.budget_ms:
                    break
        if coords:
            with torch.no_grad():
                u = repertoire.start_states(params, base, coords)
                for k, c in coords.items():
                    params[k].copy_(u[k])
                    c.z.zero_()
        return before, count

    def propose(
        self,
        params: dict[str, Tensor],
        first_v: Tensor,
        first_m: Tensor,
        start: int,
        target_v: Tensor,
        target_m: Tensor,
        w: Tensor,
        enabled: Tensor,
        observed: Tensor,
        restart: dict[str, Tensor],
    ) -> tuple[Tensor, Tensor, Tensor]:
        """:func:`pvmdnn.ers.repertoire.propose` for a window starting at s = ``start`` > 0 (``proposals``).

        The candidates are rolled through the window by this engine (:meth:`_window_state`,
        :meth:`_window_error`); the other arguments and the return value are :func:`~pvmdnn.ers.repertoire.propose`'s.
        """

        def window_error(
            u: dict[str, Tensor], v_in: Tensor, m_in: Tensor, tv: Tensor, tm: Tensor, we: Tensor
        ) -> Tensor:
            r = self.network.rollout(self._window_state(u, start), tv.shape[1], "closed", v_in, m_in)
            return self._window_error(r, tv.shape[1], tv, tm, we)

        return repertoire.propose(
            self.subspace.runs,
            self.config.proposal_candidates,
            window_error,
            params,
            first_v,
            first_m,
            target_v,
            target_m,
            w,
            enabled,
            observed,
            restart,
        )

    def make_optimizer(self, leaves: Sequence[Tensor]) -> torch.optim.Adam | ElementAdam:
        """The Adam of a time step's window: an :class:`ElementAdam` where elements may stop early."""
        cfg = self.config
        if cfg.stops_early:
            return ElementAdam(leaves, cfg.lr, cfg.betas)
        return torch.optim.Adam(leaves, lr=cfg.lr, betas=cfg.betas)

    def begin(self, first_v: Tensor, first_m: Tensor, w: Tensor) -> _Carry:
        """The loop state of ERS before time step 0.

        Args:
            first_v: The observed frame 0, (B, H, W) (the home position).
            first_m: Its softmax code, (B, D, S).
            w: (w_V, w_P) per element, (B, 2).
        """
        net, cfg = self.network, self.config
        batch = first_v.shape[0]
        # Leaf tensors U_s (layer -> (B, *shape)): the only thing the optimiser touches.
        optimised = cfg.optimised_layers
        params = {
            k: x.detach().clone().requires_grad_(k in optimised) for k, x in net.neutral_initial_internal(batch).items()
        }
        observed = (w > 0).view(batch, 2, 1, 1)  # [:, 0] masks (B, H, W) frames, [:, 1] (B, D, S) codes
        feed_prediction = cfg.unobserved_first_input == "prediction"
        proposing = None  # (B,) bool: the elements whose condition uses ERSConfig.proposals
        if cfg.uses_proposals:
            proposing = torch.tensor([cfg.proposals_for(m) for m in self.condition_names(w)], device=first_v.device)
        return _Carry(
            w=w,
            params=params,
            coords=repertoire.subspace_coordinates(
                cfg, self.subspace, w, params
            ),  # layers moved within their subspace (extensions.subspace)
            mixture=repertoire.intention_mixture(
                cfg, net, w, params
            ),  # weights over the learned intentions at s = 0, or None
            grad_masks=self.layer_masks(w, params),  # windows that slide (s > 0)
            start_masks=self.layer_masks(w, params, at_start=True),  # windows at the sequence start (s = 0)
            # Layers restarted from neutral at every window start (extensions.unoptimised_start): (B, 1, ...) 0/1.
            restart=self.restart_masks(w, params),
            observed=observed,
            kept_first=observed if feed_prediction else torch.ones_like(observed),
            proposing=proposing,
            first_v=first_v,
            first_m=first_m,
        )

    def advance(self, c: _Carry, t: int, frames_v: Tensor, frames_m: Tensor) -> _StepOutput:
        """ERS time step t (``c`` updated in place), under autograd with the network's weights frozen.

        Args:
            c: The loop state (:meth:`begin`), after time steps 0..t-1.
            t: The time step.
            frames_v: The observed frames s..t of the window, s = max(0, t - W), (B, n+1, H, W).
            frames_m: Their softmax codes, (B, n+1, D, S).

        Raises:
            ERSDivergenceError: If the loss, U_{t-W} or the predictions become NaN/inf.
        """
        net, cfg = self.network, self.config
        started = self.clock() if cfg.budget_ms is not None else None
        s = max(0, t - cfg.window)
        n = t - s
        if frames_v.shape[1] != n + 1 or frames_m.shape[1] != n + 1:
            raise ValueError(
                f"ERS time step t={t} needs frames {s}..{t}, got {frames_v.shape[1]} / {frames_m.shape[1]}"
            )
        batch = c.w.shape[0]
        if s != c.start:  # slide by one: warm-start from the state after step s-1 = the old start
            assert c.prev is not None and s == c.start + 1
            with torch.no_grad():
                for k, p in c.params.items():
                    p.copy_(c.prev.internal[k][:, 0])
                    if k in c.restart:
                        p.mul_(c.restart[k])  # u = 0 where the condition does not optimise k
                c.first_v, c.first_m = frames_v[:, 0], frames_m[:, 0]
                if cfg.unobserved_first_input == "prediction":
                    c.first_v = torch.where(c.observed[:, 0], c.first_v, c.prev.vision[:, 0])
                    c.first_m = torch.where(c.observed[:, 1], c.first_m, c.prev.motor[:, 0])
            c.start = s
        start_mixture = c.mixture if s == 0 else None  # the intentions serve the sequence-start windows only
        target_v, target_m = frames_v[:, 1:], frames_m[:, 1:]  # frames s+1..t
        clean_v = torch.where(c.observed[:, 0, None], target_v, 0.0)  # (B, n, H, W)
        clean_m = torch.where(c.observed[:, 1, None], target_m, 0.0)  # (B, n, D, S)
        jumped = torch.zeros(batch, dtype=torch.bool, device=c.w.device)
        moved = False
        if c.proposing is not None and s > 0 and n > 0:  # extensions.proposals: jump to the repertoire?
            c.first_v, c.first_m, jumped = self.propose(
                c.params, c.first_v, c.first_m, s, clean_v, clean_m, c.w, c.proposing, c.kept_first, c.restart
            )
            moved = bool(jumped.any())
        if c.optimizer is None or not cfg.keep_moments or moved:
            leaves = [c.params[k] for k in cfg.optimised_layers] + [x.z for x in c.coords.values()]
            if start_mixture is not None:
                leaves.append(start_mixture.logits)
            c.optimizer = self.make_optimizer(leaves)
        v_in, m_in = c.first_v.unsqueeze(1), c.first_m.unsqueeze(1)  # (B, 1, H, W), (B, 1, D, S)
        err0 = c.w.new_zeros(batch)
        iterations = torch.zeros(batch, dtype=torch.long, device=c.w.device)
        if n > 0:
            err0, iterations = self.optimise_window(
                c.params,
                c.optimizer,
                s,
                v_in,
                m_in,
                clean_v,
                clean_m,
                c.w,
                t,
                grad_masks=c.start_masks if s == 0 else c.grad_masks,
                coords=c.coords,
                mixture=start_mixture,
                started=started,
            )
        err, err_v, err_p = (c.w.new_zeros(batch) for _ in range(3))
        with torch.no_grad():
            # The optimised window, continued one step: output n predicts frame t+1.
            u_s = c.params if start_mixture is None else start_mixture.add_to(c.params)  # U_s in full
            r = net.rollout(self._window_state(u_s, s), n + 1, "closed", v_in, m_in, record="all")
            if n > 0:
                err = self._window_error(r, n, clean_v, clean_m, c.w)
                window = Rollout(r.vision[:, :n], r.motor[:, :n], r.motor_log[:, :n])
                err_v, err_p = prediction_errors(window, target_v, target_m)  # unweighted
            finite = torch.stack(
                [
                    torch.isfinite(err).all(),
                    torch.isfinite(err0).all(),
                    torch.isfinite(r.vision[:, -1]).all(),
                    torch.isfinite(r.motor_log[:, -1]).all(),
                    *(torch.isfinite(p).all() for p in c.params.values()),
                ]
            )
            if not bool(finite.all()):
                what = [
                    "window error after optimisation",
                    "window error before optimisation",
                    "visual prediction",
                    "proprioceptive prediction",
                    *(f"U_{{t-W}}[{k}]" for k in c.params),
                ]
                bad = [name for name, ok in zip(what, finite.tolist()) if not ok]
                raise ERSDivergenceError(
                    t,
                    f"ERS diverged at time step t={t} (window start s={s}): non-finite "
                    f"{', '.join(bad)}; lower {PREFIX}.lr (now {cfg.lr}) or check the observations "
                    "for NaN/inf",
                )
        c.prev = r
        return _StepOutput(r, u_s, err, err0, err_v, err_p, jumped, iterations)

    def _run(
        self, vision: Tensor, motor: Tensor, steps: int, w: Tensor, record: tuple[str, ...], progress: ProgressFn | None
    ) -> ERSResult:
        big_w = self.config.window
        batch = vision.shape[0]
        c = self.begin(vision[:, 0], motor[:, 0], w)
        out_v, out_m, out_mlog = [], [], []
        err, err0, err_v, err_p = (vision.new_zeros(batch, steps) for _ in range(4))
        acts: dict[str, list[Tensor]] = {k: [] for k in record}
        jumped = torch.zeros(batch, steps, dtype=torch.bool, device=vision.device)
        iterations = torch.zeros(batch, steps, dtype=torch.long, device=vision.device)
        for t in range(steps):
            s = max(0, t - big_w)
            o = self.advance(c, t, vision[:, s : t + 1], motor[:, s : t + 1])
            r = o.rollout
            err[:, t], err0[:, t], err_v[:, t], err_p[:, t] = (
                o.window_error,
                o.window_error_initial,
                o.window_vision_error,
                o.window_motor_error,
            )
            jumped[:, t], iterations[:, t] = o.jumped, o.iterations
            out_v.append(r.vision[:, -1])
            out_m.append(r.motor[:, -1])
            out_mlog.append(r.motor_log[:, -1])
            for k in record:
                acts[k].append(r.activations[k][:, -1])
            if progress is not None:
                progress(t, steps, err[:, t])
        pred_v, pred_m, pred_mlog = torch.stack(out_v, 1), torch.stack(out_m, 1), torch.stack(out_mlog, 1)
        e_v1, e_p1 = _one_step_errors(pred_v, pred_mlog, vision, motor)
        return ERSResult(
            vision=pred_v,  # (B, T', H, W)
            motor=pred_m,  # (B, T', D, S)
            vision_error=e_v1,
            motor_error=e_p1,
            activations={k: torch.stack(x, 1) for k, x in acts.items()},
            weights=w,
            window_error=err,
            window_error_initial=err0,
            window_vision_error=err_v,
            window_motor_error=err_p,
            window_start=torch.tensor(
                [max(0, t - big_w) for t in range(steps)], dtype=torch.long, device=vision.device
            ),
            final_window_initial={k: p.detach().clone() for k, p in o.u_s.items()},
            proposal_accepted=jumped,
            iterations=iterations,
        )


def entrain(
    network: PVMDNN,
    vision: Tensor,
    motor: Tensor,
    modality: Literal["vision", "motor"] = "vision",
    record: tuple[str, ...] | str = DEFAULT_RECORD,
    steps: int | None = None,
) -> ERSResult:
    """Sensory-entrainment baseline (IV.B): no error minimisation, neutral initial states u = 0.

    Visual entrainment (``modality="vision"``) feeds the external frames V̄^t to V_I at every
    step while proprioception runs in closed loop (rollout mode ``"vision_external"``);
    proprioceptive entrainment (``"motor"``) feeds P̄^t and closes the visual loop
    (``"motor_external"``). As in every rollout, the closed-loop modality's first input is its
    frame 0 (the home position); its later frames are never read.

    Args:
        network: The trained network.
        vision: Frames V̄, (B, T, H, W).
        motor: Softmax codes P̄, (B, T, D, S).
        modality: Which modality is external.
        record: Layers whose activations to return.
        steps: Time steps T' (default T); entry t predicts frame t+1.

    Returns:
        :class:`ERSResult` with the ``window_*`` fields set to ``None``.
    """
    if modality not in ("vision", "motor"):
        raise ValueError(f"entrainment modality must be 'vision' or 'motor', got {modality!r}")
    batch, length = check_inputs(network, vision, motor)
    steps = length if steps is None else int(steps)
    if not 1 <= steps <= length:
        raise ValueError(f"steps must be in [1, {length}] for sequences of {length} frames, got {steps}")
    mode = "vision_external" if modality == "vision" else "motor_external"
    with torch.no_grad():
        u0 = network.neutral_initial_internal(batch)
        r = network.rollout(u0, steps, mode, vision, motor, record=record)
    e_v, e_p = _one_step_errors(r.vision, r.motor_log, vision, motor)
    w = vision.new_tensor([[1.0, 0.0] if modality == "vision" else [0.0, 1.0]]).expand(batch, 2)
    return ERSResult(
        vision=r.vision,
        motor=r.motor,
        vision_error=e_v,
        motor_error=e_p,
        activations=dict(r.activations),
        weights=w.contiguous(),
    )

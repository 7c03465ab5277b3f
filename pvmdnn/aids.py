"""Training aids beyond the paper: small objects that change the training pass, each checking its own key.

The paper trains P-VMDNN in pure closed loop from the learned initial states u^0 (Section II.E). Every aid
here is off by default (the paper's training) and is one key of ``model.init_args``:

* :class:`TeacherForcing` (``teacher_forcing``, ``teacher_forcing_epochs``): fed-back inputs mixed with targets.
* :class:`IntentionDropout` (``intention_dropout``): one pathway starts from the neutral u = 0.
* :class:`PathwayReset` (``pathway_reset``) and :class:`PathwaySwap` (``pathway_swap``): one pathway reset
  to neutral, or swapped for another sequence's, at a step t_r mid-sequence.
* :class:`SlowStatePenalty` (``slow_state_penalty``): λ times the slow layers' activity added to the loss.
* :class:`LrScales` (``lr_scales``): learning-rate multipliers by parameter name or module prefix.
* :class:`VisionBiasFromData` (``vision_bias_from_data``): the visual output bias starts at the data's mean.

:class:`TrainingAids` builds them from the module's hyper-parameters, holds the rules for combining them
(``aid_pathways``) and runs the aided training pass. Plain PyTorch; no Lightning import. Random draws use
``generator`` (default: torch's global one, so a seeded fit repeats).
"""

from __future__ import annotations

import inspect
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from pvmdnn.network import PROPRIO_LAYERS, PVMDNN, SLOW_LAYERS, Rollout, swap_partners

AID_PATHWAYS = ("both", "visual", "proprioceptive")  # which pathway the training aids may drop, reset or swap
AIDS = ("intention_dropout", "pathway_reset", "pathway_swap")  # the keys of a per-aid aid_pathways mapping
REMOVED = ("fast_reset", "sequence_chain")  # aids of earlier versions: a saved 0 is dropped, anything else refused


def check_probability(key: str, p: float) -> float:
    """``p`` as a float, or a ValueError naming ``model.<key>`` unless 0 <= p <= 1."""
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"model.{key} must be in [0, 1], got {p}")
    return float(p)


def check_pathways(key: str, pathways: str) -> str:
    """``pathways`` if it is one of :data:`AID_PATHWAYS`, else a ValueError naming ``key``."""
    if pathways not in AID_PATHWAYS:
        raise ValueError(f"{key} must be one of {list(AID_PATHWAYS)}, got {pathways!r}")
    return pathways


def drop_removed_aids(init_args: dict[str, Any], where: str) -> bool:
    """Drop, in place, the keys of removed aids (:data:`REMOVED`) that are 0; refuse any other value.

    Args:
        init_args: A model's ``init_args`` (or a checkpoint's hyper-parameters).
        where: What holds them, for the error (e.g. the config file).

    Returns:
        Whether a key was dropped.
    """
    found = [k for k in REMOVED if k in init_args]
    on = {k: init_args[k] for k in found if init_args[k]}
    if on:
        raise ValueError(
            f"{where}: model.{', model.'.join(on)} = {', '.join(map(repr, on.values()))}: these training aids "
            f"were removed; this version can only load the run with them at 0"
        )
    for k in found:
        del init_args[k]
    return bool(found)


def drop_intentions(
    u0: dict[str, Tensor],
    p: float,
    return_masks: bool = False,
    pathways: str = "both",
    draw: Tensor | None = None,
    generator: torch.Generator | None = None,
) -> dict[str, Tensor]:
    """u^0 with, per sequence and with probability p, one pathway's layers set to the neutral 0.

    A draw r ~ U(0, 1) per sequence. With ``pathways="both"``, r < p/2 neutralises the proprioceptive layers
    and p/2 <= r < p the visual ones; with ``"visual"`` / ``"proprioceptive"``, r < p neutralises that
    pathway and the other is never touched.

    Args:
        u0: layer -> (B, *shape) initial internal states.
        p: The probability.
        return_masks: Return the per-layer 0/1 multipliers (B, 1, ...) instead of the states.
        pathways: One of :data:`AID_PATHWAYS`.
        draw: (B,) values of r to use instead of new ones (to share one draw between aids).
        generator: Of the draw (default torch's global generator).
    """
    ref = u0["PS"]
    r = torch.rand(ref.shape[0], device=ref.device, generator=generator) if draw is None else draw  # (B,)
    never = torch.ones_like(r, dtype=torch.bool)
    if pathways == "both":
        keep = {"P": r >= p / 2, "V": (r < p / 2) | (r >= p)}  # (B,) bool
    elif pathways == "visual":
        keep = {"P": never, "V": r >= p}
    elif pathways == "proprioceptive":
        keep = {"P": r >= p, "V": never}
    else:
        raise ValueError(f"pathways must be one of {list(AID_PATHWAYS)}, got {pathways!r}")
    out = {}
    for k, x in u0.items():
        m = keep["P" if k in PROPRIO_LAYERS else "V"].to(x.dtype).view(-1, *([1] * (x.dim() - 1)))  # (B, 1, ...)
        out[k] = m if return_masks else x * m
    return out


def random_partners(
    batch_size: int, device: torch.device | str | None = None, generator: torch.Generator | None = None
) -> Tensor:
    """``source`` (B,) pairing sequence b with b + k mod B, k drawn in 1..B-1: never the sequence itself."""
    shift = int(torch.randint(1, batch_size, (), generator=generator))
    return swap_partners(batch_size, shift, device)


@dataclass(frozen=True)
class TeacherForcing:
    """β of the fed-back inputs: at t > 0 the input is (1 - β)·prediction + β·target.

    Attributes:
        beta: β at epoch 0 (``model.teacher_forcing``).
        epochs: Epochs over which β falls linearly to 0 (``model.teacher_forcing_epochs``); ``None`` keeps it.
    """

    beta: float = 0.0
    epochs: int | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "beta", check_probability("teacher_forcing", self.beta))
        if self.epochs is not None and self.epochs < 1:
            raise ValueError(f"model.teacher_forcing_epochs must be >= 1 or null, got {self.epochs}")

    def at(self, epoch: int) -> float:
        """β of training epoch ``epoch``."""
        if self.epochs is None:
            return self.beta
        return self.beta * max(0.0, 1.0 - epoch / self.epochs)


@dataclass(frozen=True)
class IntentionDropout:
    """With probability p a sequence starts one pathway from the neutral u^0 = 0 (``model.intention_dropout``)."""

    p: float = 0.0
    pathways: str = "both"

    def __post_init__(self) -> None:
        object.__setattr__(self, "p", check_probability("intention_dropout", self.p))

    def __call__(self, u0: dict[str, Tensor], generator: torch.Generator | None = None) -> dict[str, Tensor]:
        """u^0 with the dropped pathways at 0 (one draw per sequence when p > 0, none otherwise)."""
        if self.p == 0:
            return u0
        return drop_intentions(u0, self.p, pathways=self.pathways, generator=generator)


@dataclass(frozen=True)
class PathwayReset:
    """With probability p a sequence has one pathway reset to u = v = 0 at t_r (``model.pathway_reset``)."""

    p: float = 0.0
    pathways: str = "both"

    def __post_init__(self) -> None:
        object.__setattr__(self, "p", check_probability("pathway_reset", self.p))

    def masks(self, u0: dict[str, Tensor], draw: Tensor) -> dict[str, Tensor]:
        """layer -> 0/1 (B, 1, ...): 0 where the pathway is reset, for the shared per-sequence ``draw`` (B,)."""
        return drop_intentions(u0, self.p, return_masks=True, pathways=self.pathways, draw=draw)


@dataclass(frozen=True)
class PathwaySwap:
    """With probability p a sequence has one pathway swapped at t_r for another sequence's (``model.pathway_swap``)."""

    p: float = 0.0
    pathways: str = "both"

    def __post_init__(self) -> None:
        object.__setattr__(self, "p", check_probability("pathway_swap", self.p))

    def active(self, batch_size: int) -> bool:
        """Whether it acts on a batch of ``batch_size`` sequences (a swap needs a second sequence)."""
        return self.p > 0 and batch_size >= 2

    def masks(self, u0: dict[str, Tensor], draw: Tensor) -> dict[str, Tensor]:
        """layer -> 0/1 (B, 1, ...): 0 where the pathway is swapped, for the shared per-sequence ``draw`` (B,)."""
        return drop_intentions(u0, self.p, return_masks=True, pathways=self.pathways, draw=draw)

    def rest(self, draw: Tensor) -> Tensor:
        """The draw left to a reset: r - p where r >= p, and 2 (never reset) for the swapped sequences."""
        return torch.where(draw < self.p, 2.0, draw - self.p)


@dataclass(frozen=True)
class SlowStatePenalty:
    """λ Σ_t (mean_i (u_i^t)² of V_S + mean_i (u_i^t)² of P_S) per sequence (``model.slow_state_penalty``)."""

    weight: float = 0.0

    def __post_init__(self) -> None:
        if not (self.weight >= 0 and self.weight < float("inf")):
            raise ValueError(f"model.slow_state_penalty must be a finite number >= 0, got {self.weight}")
        object.__setattr__(self, "weight", float(self.weight))

    @property
    def record(self) -> tuple[str, ...]:
        """The layers whose internal states the rollout must record."""
        return SLOW_LAYERS if self.weight > 0 else ()

    @staticmethod
    def activity(rollout: Rollout) -> Tensor:
        """Σ_t (mean_i (u_i^t)² of V_S + of P_S), averaged over the batch (recorded u needed)."""
        per_layer = [rollout.internal[k].pow(2).flatten(2).mean(2).sum(1) for k in SLOW_LAYERS]  # (B,) each
        return torch.stack(per_layer).sum(0).mean()

    def __call__(self, rollout: Rollout) -> Tensor | None:
        """λ · :meth:`activity`, or ``None`` when λ = 0."""
        return self.weight * self.activity(rollout) if self.weight > 0 else None


def _matches(key: str, name: str) -> bool:
    """Whether an ``lr_scales`` key names parameter ``name`` or a module above it (``network.visual``)."""
    return name == key or name.startswith(key + ".")


class LrScales:
    """Learning-rate multipliers by parameter name or module prefix (``model.lr_scales``).

    Each key's parameters get their own optimizer parameter group at scale × the optimizer's lr (a schedule
    scales every group alike). With Adam each weight moves by about lr per step whatever its fan-in, so the
    summed drive of the V_S → P_S kernel (1404 inputs per P_S unit) can grow about 1404 / 20 times faster than
    that of P_M → P_S; a scale of 1/√1404 ≈ 0.027 evens that out. The paper: none.

    Args:
        scales: key -> scale > 0; a key is a parameter name or a module prefix (``network.visual``).
        names: Every parameter name of the module, to check the keys against.
    """

    def __init__(self, scales: Mapping[str, float] | None, names: Iterable[str]) -> None:
        names = list(names)
        for key, scale in (scales or {}).items():
            if not any(_matches(key, n) for n in names):
                raise ValueError(
                    f"model.lr_scales: no parameter named {key!r} nor under it; expected a parameter name or "
                    "module prefix, e.g. network.k_v2p or network.visual"
                )
            if not (scale > 0 and scale < float("inf")):
                raise ValueError(f"model.lr_scales.{key} must be a finite number > 0, got {scale}")
        self.scales = {k: float(v) for k, v in (scales or {}).items()}

    def groups(self, named_parameters: Iterable[tuple[str, torch.nn.Parameter]]) -> list[dict[str, Any]]:
        """Optimizer parameter groups: the unscaled rest first, then one per key (``lr_scale``) that has
        parameters; a parameter that several keys match goes to the longest key."""
        by_key: dict[str | None, list[torch.nn.Parameter]] = {None: [], **{k: [] for k in self.scales}}
        for name, p in named_parameters:
            keys = [k for k in self.scales if _matches(k, name)]
            by_key[max(keys, key=len) if keys else None].append(p)
        groups: list[dict[str, Any]] = [{"params": by_key[None]}]
        return groups + [{"params": by_key[k], "lr_scale": s} for k, s in self.scales.items() if by_key[k]]

    @staticmethod
    def apply(optimizer: torch.optim.Optimizer) -> torch.optim.Optimizer:
        """Scale each group's lr (set by the optimizer factory) by its ``lr_scale``."""
        for group in optimizer.param_groups:
            group["lr"] = group["lr"] * group.get("lr_scale", 1.0)
        return optimizer


@dataclass(frozen=True)
class VisionBiasFromData:
    """Start the visual output bias at atanh of the training frames' mean pixel (``model.vision_bias_from_data``)."""

    enabled: bool = False

    def apply(self, network: PVMDNN, vision: Tensor) -> None:
        """Set ``network.visual.b_out`` from the training frames ``vision`` (N, L, H, W) (when enabled)."""
        if not self.enabled:
            return
        mean = vision.double().mean().clamp(-0.99, 0.99)  # v̄ over every pixel and step
        with torch.no_grad():
            network.visual.b_out.fill_(float(torch.atanh(mean)))


@dataclass
class AidedRollout:
    """What a training step takes from :meth:`TrainingAids.rollout`.

    Attributes:
        rollout: The closed-loop predictions of frames 1..L-1, (B, L-1, ...).
        teacher_forcing: β of the pass.
        penalty: The slow-state penalty (a scalar), or ``None`` when it is off.
    """

    rollout: Rollout
    teacher_forcing: float
    penalty: Tensor | None


class TrainingAids:
    """The training aids of one model and the rules for combining them.

    Args:
        teacher_forcing: β at the first epoch: during training a fed-back input at t > 0 is
            (1 - β)·prediction + β·target (the MTRNN papers' mix of closed- and open-loop input).
            The paper trains in pure closed loop, β = 0 (the default). Validation, generation,
            ERS and the test always run in pure closed loop.
        teacher_forcing_epochs: Epochs over which β falls linearly to 0 (then pure closed loop);
            ``None`` keeps β constant.
        intention_dropout: Probability that a training sequence starts one pathway, the visual or the
            proprioceptive one with equal chance, from the neutral state u = 0 instead of its learned
            initial state; that pathway must then read the sequence's intention from the other one
            through the V_S / P_S lateral kernels, as in ERS, which starts from neutral states and sees
            one modality only. A training aid for cross-modal recall; the paper: 0 (the default).
        pathway_reset: Probability that a training sequence has one pathway, the visual or the
            proprioceptive one with equal chance, reset to the neutral state (u = v = 0) at a step t_r drawn
            uniformly from 1..L-2 (one t_r per batch). Unlike ``intention_dropout`` (t = 0 only), the pathway
            must then recover the *ongoing* primitive from the other one mid-sequence, which is what ERS on
            one modality needs when the observed primitive changes (the test sequences concatenate four).
            A training aid; the paper: 0 (the default).
        pathway_swap: Probability that a training sequence has one pathway, the visual or the proprioceptive
            one with equal chance, swapped at a step t_r (drawn as for ``pathway_reset``) for the same pathway
            of another sequence of the batch: u, v and the fed-back input of that pathway become those of the
            other sequence's trajectory at t_r, while the targets stay this sequence's. The pathway must then
            *switch* primitives, following the other pathway through the lateral kernels, which is what ERS on
            one modality asks of the unobserved pathway when the observed primitive changes. A training aid;
            the paper: 0 (the default). Not combined with ``pathway_reset`` unless ``aid_pathways`` gives the
            two aids different single pathways.
        aid_pathways: Which pathway ``intention_dropout``, ``pathway_reset`` and ``pathway_swap`` act on:
            ``"both"`` (each with equal chance, the default), ``"visual"`` or ``"proprioceptive"`` (that one
            only, with the full probability). ``"visual"`` with ``pathway_swap`` asks only V to follow P_S back
            to the ongoing primitive, the direction ERS on proprioception needs for recalling vision. A mapping
            aid -> pathway sets it per aid (aids left out: ``"both"``), e.g. ``{pathway_swap: proprioceptive,
            pathway_reset: visual}``: then ``pathway_swap`` and ``pathway_reset`` may be combined, at one
            step t_r per batch and on disjoint sets of sequences (one draw r per sequence: r < p_swap swaps,
            p_swap <= r < p_swap + p_reset resets; so p_swap + p_reset <= 1).
        slow_state_penalty: λ of an activity penalty added to the training loss, λ Σ_t (mean_i (u_i^t)² of V_S +
            mean_i (u_i^t)² of P_S) per sequence: it keeps the slow layers' internal states out of the tanh's
            flat tails, where a layer no longer responds to its inputs (the lateral V_S → P_S drive was found to
            push P_S to |u| ≈ 50, one saturated state for every primitive, which neither the lateral kernels nor
            ERS can move). Logged as ``train/slow_state_penalty``. The paper: 0 (the default).
        vision_bias_from_data: Start the bias of the visual output layer at atanh of the training
            frames' mean pixel (when a fit starts from scratch), so that the first prediction is the
            mean grey level. From the zero start (the paper) Adam's first steps move every weight of
            the output kernel the same way and drive the prediction into tanh's flat tail: black
            frames, on which E_V's gradient nearly vanishes for hundreds of steps. Default: off.
    """

    def __init__(
        self,
        teacher_forcing: float = 0.0,
        teacher_forcing_epochs: int | None = None,
        intention_dropout: float = 0.0,
        pathway_reset: float = 0.0,
        pathway_swap: float = 0.0,
        aid_pathways: str | dict[str, str] = "both",
        slow_state_penalty: float = 0.0,
        vision_bias_from_data: bool = False,
    ) -> None:
        if isinstance(aid_pathways, Mapping):
            unknown = [a for a in aid_pathways if a not in AIDS]
            if unknown:
                raise ValueError(f"model.aid_pathways: unknown aids {unknown}; expected some of {list(AIDS)}")
            for aid, pathways in aid_pathways.items():
                check_pathways(f"model.aid_pathways.{aid}", pathways)
            aid_pathways = dict(aid_pathways)
        else:
            check_pathways("model.aid_pathways", aid_pathways)
        self.aid_pathways = aid_pathways
        self.teacher_forcing = TeacherForcing(teacher_forcing, teacher_forcing_epochs)
        self.intention_dropout = IntentionDropout(intention_dropout, self.pathways_for("intention_dropout"))
        self.pathway_reset = PathwayReset(pathway_reset, self.pathways_for("pathway_reset"))
        self.pathway_swap = PathwaySwap(pathway_swap, self.pathways_for("pathway_swap"))
        self.slow_state_penalty = SlowStatePenalty(slow_state_penalty)
        self.vision_bias_from_data = VisionBiasFromData(bool(vision_bias_from_data))
        swap, reset = self.pathway_swap, self.pathway_reset
        if swap.p > 0 and reset.p > 0:
            if "both" in (swap.pathways, reset.pathways) or swap.pathways == reset.pathways:
                raise ValueError(
                    f"model.pathway_swap ({swap.p}) and model.pathway_reset ({reset.p}) can only be "
                    "combined on different pathways, e.g. model.aid_pathways {pathway_swap: proprioceptive, "
                    f"pathway_reset: visual}}; got {swap.pathways!r} and {reset.pathways!r}: set one of them to 0 "
                    "or map them"
                )
            if swap.p + reset.p > 1:
                raise ValueError(
                    f"model.pathway_swap + model.pathway_reset must be <= 1 (they act on disjoint sequences), "
                    f"got {swap.p} + {reset.p}"
                )

    @classmethod
    def from_hparams(cls, hparams: Mapping[str, Any]) -> TrainingAids:
        """The aids of a model's hyper-parameters (the keys of this class's arguments; others are ignored)."""
        names = [n for n in inspect.signature(cls.__init__).parameters if n != "self"]
        return cls(**{n: hparams[n] for n in names if n in hparams})

    def pathways_for(self, aid: str) -> str:
        """``"both"``, ``"visual"`` or ``"proprioceptive"``: the pathway(s) that ``aid`` acts on (``aid_pathways``)."""
        if isinstance(self.aid_pathways, dict):
            return self.aid_pathways.get(aid, "both")
        return self.aid_pathways

    def rollout(
        self,
        network: PVMDNN,
        batch: dict[str, Tensor],
        u0: dict[str, Tensor],
        epoch: int = 0,
        generator: torch.Generator | None = None,
        record: tuple[str, ...] | str = (),
    ) -> AidedRollout:
        """The aided closed-loop training pass of ``batch`` from its learned initial states ``u0``.

        The draws, in order: the intention dropout's r (B,) (if on); then, if a reset or swap acts and
        L - 1 >= 2, t_r in 1..L-2 and one r (B,) shared by the swap and the reset, then the swap's partner
        shift. With every aid off it is the paper's closed loop.

        Args:
            network: The network.
            batch: ``vision`` (B, L, H, W), ``motor`` (B, L, D, S).
            u0: layer -> (B, *shape): the batch's learned initial states u^0.
            epoch: The training epoch (for β).
            generator: Of every draw (default torch's global generator).
            record: Layers to record beyond what the penalty needs (as :meth:`PVMDNN.rollout`).
        """
        beta = self.teacher_forcing.at(epoch)
        needs = self.slow_state_penalty.record
        if needs and record != "all":
            record = tuple(dict.fromkeys((*record, *needs)))
        u0 = self.intention_dropout(u0, generator)
        vision, motor = batch["vision"], batch["motor"]
        steps, batch_size = vision.shape[1] - 1, vision.shape[0]
        swapping = self.pathway_swap.active(batch_size)
        if steps >= 2 and (swapping or self.pathway_reset.p > 0):
            t_r = int(torch.randint(1, steps, (), generator=generator))  # one reset / swap step per batch
            draw = torch.rand(batch_size, device=vision.device, generator=generator)  # one r per sequence
            swap, source, reset = {}, None, {}
            if swapping:
                swap = self.pathway_swap.masks(u0, draw)
                draw = self.pathway_swap.rest(draw)  # a reset acts on the other sequences only
                source = random_partners(batch_size, vision.device, generator)
            if self.pathway_reset.p > 0:
                reset = self.pathway_reset.masks(u0, draw)
            rollout = network.rollout_with_reset(
                u0, steps, vision, motor, t_r, swap, record, beta, source=source, reset=reset
            )
        else:
            rollout = network.rollout(u0, steps, "closed", vision, motor, record, teacher_forcing=beta)
        return AidedRollout(rollout, beta, self.slow_state_penalty(rollout))

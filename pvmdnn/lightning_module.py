"""LightningModule: closed-loop BPTT training of P-VMDNN with E = E_V + E_P.

Only training logic lives here; the equations are in :mod:`pvmdnn.network`.
"""

from __future__ import annotations

from typing import Any

import lightning as L
import torch
from lightning.pytorch.cli import LRSchedulerCallable, OptimizerCallable
from lightning.pytorch.utilities import rank_zero_info
from torch import Tensor

from pvmdnn.codec import SoftmaxCodec
from pvmdnn.config import ProprioceptivePathwayConfig, VisualPathwayConfig
from pvmdnn.ers import ERSConfig, StateSubspace
from pvmdnn.evaluation import (
    CONDITIONS,
    RecognitionTarget,
    ers_subspace,
    experiment2_sums,
    outside_inference_mode,
    recognition_nan_reason,
    recognition_targets,
    replay_sums,
    scores_from_sums,
)
from pvmdnn.network import (
    FAST_LAYERS,
    LAYERS,
    LOSS_REDUCTIONS,
    PROPRIO_LAYERS,
    PVMDNN,
    SLOW_LAYERS,
    Rollout,
    prediction_errors,
    reduce_errors,
    swap_partners,
)

SIZE_KEYS = ("image_size", "num_joints", "softmax_units", "num_sequences", "visual", "proprio")
AID_PATHWAYS = ("both", "visual", "proprioceptive")  # which pathway the training aids may drop, reset or swap
AIDS = ("intention_dropout", "pathway_reset", "fast_reset", "pathway_swap", "sequence_chain")  # aid_pathways keys


def _matches(key: str, name: str) -> bool:
    """Whether an ``lr_scales`` key names parameter ``name`` or a module above it (``network.visual``)."""
    return name == key or name.startswith(key + ".")


def _norm(value: Any) -> Any:
    """Comparable form of a size hyperparameter (dataclasses, tuples and lists alike)."""
    if hasattr(value, "__dataclass_fields__"):
        return {k: _norm(getattr(value, k)) for k in value.__dataclass_fields__}
    if isinstance(value, dict):
        return {k: _norm(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_norm(v) for v in value]
    return value


class NonFiniteLossError(FloatingPointError):
    """The loss or a gradient became NaN or inf."""


class PVMDNNModule(L.LightningModule):
    """Trains P-VMDNN in the closed-loop manner of Section II.E.

    At each step the network's predictions (V_O^t, P_O^t) are its inputs at t+1; the
    first inputs are the sequence's frame 0 and proprioception 0. The targets are the
    one-step-ahead frames v̄^{t+1}, ȳ^{t+1}. Per sequence

        E = w_V E_V + w_P E_P,  E_V = Σ_t Σ_i (v̄_i^t - v_i^t)^2,  E_P = Σ_t Σ_i ȳ_i^t log(ȳ_i^t / y_i^t),

    (the paper: w_V = w_P = 1) and the loss is the mean of E over the sequences of the batch; gradients flow through
    the whole sequence (BPTT) into kernels, weights, biases and the sequence's learned
    initial states u^0.

    Args:
        image_size: (H, W) of the frames (linked from the data).
        num_joints: Joints D (linked from the data).
        softmax_units: Softmax units S per joint (linked from the data).
        num_sequences: Training sequences, one u^0 each (linked from the data).
        codec: Keyword arguments of :class:`~pvmdnn.codec.SoftmaxCodec` (linked from the data),
            used to decode predicted softmax codes to angles.
        visual: Visual pathway sizes (Table 1 by default); from Python a mapping of its fields is accepted too.
        proprio: Proprioceptive pathway sizes (Table 1 by default); a mapping too.
        impl: ``"fast"`` or ``"reference"`` implementation of the equations.
        optimizer: Optimizer factory over the parameters (YAML ``class_path``/``init_args``);
            the paper: Adam, lr 0.001.
        lr_scheduler: Optional learning-rate schedule over the optimizer (YAML ``class_path``/``init_args``,
            e.g. ``torch.optim.lr_scheduler.CosineAnnealingLR``), stepped once per epoch. The paper uses none.
        image_log_every_n_epochs: Period of the target-vs-predicted image grid and joint figure.
        ers: ERS settings of ``trainer.test`` (default: the paper's W=30, 50 iterations, lr 0.1); from
            Python a mapping of :class:`~pvmdnn.ers.ERSConfig`'s fields is accepted too.
        test_conditions: Experiment 2 conditions that ``trainer.test`` scores (default all four:
            ``ers_vision``, ``ers_motor``, ``entrain_vision``, ``entrain_motor``).
        test_steps: ERS time steps per test sequence (default: the whole sequence).
        recognition_layers: The layers whose activations ``trainer.test`` compares with the training
            primitives' to recognise the primitive: one list for every condition (default the slow
            layers V_S, P_S), or a mapping modality -> list that scores the ERS and the entrainment
            condition of a modality on the same layers (e.g. ``{vision: [VF, VM, VS], motor: [PF, PM, PS]}``).
        vision_weight: w_V of the training loss (the paper: 1).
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
        fast_reset: Probability that a training sequence has the fast and middle layers of one pathway
            (V_F, V_M or P_F, P_M, equal chance) reset to neutral at the same step t_r, its slow layer kept:
            the pathway must regenerate the ongoing primitive from its slow layer, so the slow layer has to
            keep carrying it (instead of settling into one state shared by all primitives) and is worth
            inferring by ERS. A training aid; the paper: 0 (the default).
        pathway_swap: Probability that a training sequence has one pathway, the visual or the proprioceptive
            one with equal chance, swapped at a step t_r (drawn as for ``pathway_reset``) for the same pathway
            of another sequence of the batch: u, v and the fed-back input of that pathway become those of the
            other sequence's trajectory at t_r, while the targets stay this sequence's. The pathway must then
            *switch* primitives, following the other pathway through the lateral kernels, which is what ERS on
            one modality asks of the unobserved pathway when the observed primitive changes. A training aid;
            the paper: 0 (the default). Not combined with ``fast_reset``, nor with ``pathway_reset`` unless
            ``aid_pathways`` gives the two aids different single pathways.
        sequence_chain: Probability that a training batch is run as joined sequences: every sequence b is
            followed by another sequence of the batch (its frames 1..L-1 appended; all primitives start and end
            at the home posture, so the join is continuous, as in the ERS test sequences), and at the seam one
            pathway, the visual or the proprioceptive one with equal chance, takes the appended sequence's
            learned initial state while the other carries on from the first sequence's end and must switch
            to the new primitive through the lateral kernels (:meth:`~pvmdnn.network.PVMDNN.rollout_chained`).
            This trains what ERS on one modality asks of the unobserved pathway after the first primitive of
            a test sequence, which a network trained on single primitives never meets: running on past the
            training length and switching primitives from another primitive's end. A joined batch has twice
            the steps, so its loss (a sum over time) and its cost are about twice a plain batch's. A training
            aid; the paper: 0 (the default).
        aid_pathways: Which pathway ``intention_dropout``, ``pathway_reset``, ``fast_reset``,
            ``pathway_swap`` and ``sequence_chain`` act on: ``"both"`` (each with equal chance, the default),
            ``"visual"`` or ``"proprioceptive"`` (that one only, with the full probability). ``"visual"`` with
            ``pathway_swap`` asks only V to follow P_S back to the ongoing primitive, the direction ERS
            on proprioception needs for recalling vision (docs/results.md reports what it gave). A mapping
            aid -> pathway sets it per aid (aids left out: ``"both"``), e.g. ``{pathway_swap: proprioceptive,
            pathway_reset: visual}``: then ``pathway_swap`` and ``pathway_reset`` may be combined, at one
            step t_r per batch and on disjoint sets of sequences (one draw r per sequence: r < p_swap swaps,
            p_swap <= r < p_swap + p_reset resets; so p_swap + p_reset <= 1).
        slow_state_penalty: λ of an activity penalty added to the training loss, λ Σ_t (mean_i (u_i^t)² of V_S +
            mean_i (u_i^t)² of P_S) per sequence: it keeps the slow layers' internal states out of the tanh's
            flat tails, where a layer no longer responds to its inputs (the lateral V_S → P_S drive was found to
            push P_S to |u| ≈ 50, one saturated state for every primitive, which neither the lateral kernels nor
            ERS can move). Logged as ``train/slow_state_penalty``. The paper: 0 (the default).
        lr_scales: Learning-rate multipliers by parameter name or module prefix (e.g. ``{network.k_v2p: 0.027}``,
            or ``{network.visual: 1.43}`` for every parameter under ``network.visual.``): each key's parameters
            get their own optimizer parameter group at ``scale`` × the optimizer's lr (a schedule scales every
            group alike); a parameter that several keys match takes the longest one's scale. With Adam each
            weight moves by about lr per step whatever its fan-in, so the summed drive of the V_S → P_S kernel
            (1404 inputs per P_S unit) can grow about 1404 / 20 times faster than that of P_M → P_S; a scale
            of 1/√1404 ≈ 0.027 evens that out. The paper: none.
        motor_weight: w_P of the training loss (the paper: 1). E_V sums 3072 pixels per step and E_P
            20 softmax units, so with w_P = 1 the vision error dominates every shared weight,
            including the P pathway's through the P_S → V_S lateral kernel.
        loss_reduction: ``"sum"`` (the paper's Eq. (5)-(7), the default) or ``"mean"`` (the authors'
            release: E_V averaged over pixels and steps, E_P over steps; :func:`~pvmdnn.network.reduce_errors`).
            ``"mean"`` weighs E_P as ``motor_weight`` = H·W (3072) does under ``"sum"``, up to a constant
            factor. Applies to the training and validation losses (and their logged E_V, E_P); ERS sums.
        lateral_timing: ``"paper"`` (the default: P_S^t reads V_S^t, V_S^t reads P_S^{t-1}) or ``"previous"``
            (both read the other slow layer at t-1, as the authors' release does); see :class:`~pvmdnn.network.PVMDNN`.
        vision_bias_from_data: Start the bias of the visual output layer at atanh of the training
            frames' mean pixel (when a fit starts from scratch), so that the first prediction is the
            mean grey level. From the zero start (the paper) Adam's first steps move every weight of
            the output kernel the same way and drive the prediction into tanh's flat tail: black
            frames, on which E_V's gradient nearly vanishes for hundreds of steps. Default: off.
    """

    def __init__(
        self,
        image_size: tuple[int, int] = (48, 64),
        num_joints: int = 2,
        softmax_units: int = 10,
        num_sequences: int = 16,
        codec: dict[str, Any] | None = None,
        visual: VisualPathwayConfig | None = None,
        proprio: ProprioceptivePathwayConfig | None = None,
        impl: str = "fast",
        optimizer: OptimizerCallable = torch.optim.Adam,
        lr_scheduler: LRSchedulerCallable | None = None,
        image_log_every_n_epochs: int = 50,
        ers: ERSConfig | None = None,
        test_conditions: list[str] | None = None,
        test_steps: int | None = None,
        recognition_layers: list[str] | dict[str, list[str]] | None = None,
        vision_weight: float = 1.0,
        motor_weight: float = 1.0,
        teacher_forcing: float = 0.0,
        teacher_forcing_epochs: int | None = None,
        intention_dropout: float = 0.0,
        pathway_reset: float = 0.0,
        fast_reset: float = 0.0,
        pathway_swap: float = 0.0,
        sequence_chain: float = 0.0,
        aid_pathways: str | dict[str, str] = "both",
        slow_state_penalty: float = 0.0,
        lr_scales: dict[str, float] | None = None,
        loss_reduction: str = "sum",
        lateral_timing: str = "paper",
        vision_bias_from_data: bool = False,
    ) -> None:
        super().__init__()
        if loss_reduction not in LOSS_REDUCTIONS:
            raise ValueError(f"model.loss_reduction must be one of {list(LOSS_REDUCTIONS)}, got {loss_reduction!r}")
        if lateral_timing not in PVMDNN.LATERAL_TIMINGS:
            raise ValueError(
                f"model.lateral_timing must be one of {list(PVMDNN.LATERAL_TIMINGS)}, got {lateral_timing!r}"
            )
        self.loss_reduction = loss_reduction
        if image_log_every_n_epochs < 1:
            raise ValueError(f"model.image_log_every_n_epochs must be >= 1, got {image_log_every_n_epochs}")
        self.save_hyperparameters(ignore=["optimizer", "lr_scheduler"])
        if isinstance(visual, dict):  # e.g. PVMDNNModule(..., visual={"channels": [4, 8, 12]}) from Python
            visual = VisualPathwayConfig(**visual)
        if isinstance(proprio, dict):
            proprio = ProprioceptivePathwayConfig(**proprio)
        self.network = PVMDNN(
            image_size, num_joints, softmax_units, num_sequences, visual, proprio, impl, lateral_timing
        )
        codec = dict(codec or {})
        codec.setdefault("units", softmax_units)
        self.codec = SoftmaxCodec(**codec)
        if self.codec.units != softmax_units:
            raise ValueError(f"model.codec has {self.codec.units} units but softmax_units={softmax_units}")
        self.optimizer_factory = optimizer
        self.lr_scheduler_factory = lr_scheduler
        self.image_log_every_n_epochs = image_log_every_n_epochs
        if isinstance(ers, dict):  # e.g. PVMDNNModule(..., ers={"window": 10}) from Python
            ers = ERSConfig.from_mapping(ers)  # the flat layout of earlier versions too
        if ers is not None and not isinstance(ers, ERSConfig):
            raise TypeError(f"model.ers must be an ERSConfig or a mapping of its fields, got {type(ers).__name__}")
        self.ers_config = ers or ERSConfig()
        self.test_conditions = list(test_conditions or CONDITIONS)
        unknown = [c for c in self.test_conditions if c not in CONDITIONS]
        if unknown:
            raise ValueError(f"model.test_conditions: unknown {unknown}; expected some of {list(CONDITIONS)}")
        if test_steps is not None and test_steps < 1:
            raise ValueError(f"model.test_steps must be >= 1 or null, got {test_steps}")
        self.test_steps = test_steps
        for key, w in (
            ("vision_weight", vision_weight),
            ("motor_weight", motor_weight),
            ("slow_state_penalty", slow_state_penalty),
        ):
            if not (w >= 0 and w < float("inf")):
                raise ValueError(f"model.{key} must be a finite number >= 0, got {w}")
        for key, p in (
            ("teacher_forcing", teacher_forcing),
            ("intention_dropout", intention_dropout),
            ("pathway_reset", pathway_reset),
            ("fast_reset", fast_reset),
            ("pathway_swap", pathway_swap),
            ("sequence_chain", sequence_chain),
        ):
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"model.{key} must be in [0, 1], got {p}")
        self.aid_pathways = self._check_aid_pathways(aid_pathways)
        if pathway_swap > 0 and fast_reset > 0:
            raise ValueError(
                f"model.pathway_swap ({pathway_swap}) cannot be combined with model.fast_reset ({fast_reset}): "
                "set one of them to 0"
            )
        if pathway_swap > 0 and pathway_reset > 0:
            swapped, reset = self.pathways_for("pathway_swap"), self.pathways_for("pathway_reset")
            if "both" in (swapped, reset) or swapped == reset:
                raise ValueError(
                    f"model.pathway_swap ({pathway_swap}) and model.pathway_reset ({pathway_reset}) can only be "
                    "combined on different pathways, e.g. model.aid_pathways {pathway_swap: proprioceptive, "
                    f"pathway_reset: visual}}; got {swapped!r} and {reset!r}: set one of them to 0 or map them"
                )
            if pathway_swap + pathway_reset > 1:
                raise ValueError(
                    f"model.pathway_swap + model.pathway_reset must be <= 1 (they act on disjoint sequences), "
                    f"got {pathway_swap} + {pathway_reset}"
                )
        if teacher_forcing_epochs is not None and teacher_forcing_epochs < 1:
            raise ValueError(f"model.teacher_forcing_epochs must be >= 1 or null, got {teacher_forcing_epochs}")
        self.vision_weight, self.motor_weight = float(vision_weight), float(motor_weight)
        self.slow_state_penalty = float(slow_state_penalty)
        self.teacher_forcing, self.teacher_forcing_epochs = float(teacher_forcing), teacher_forcing_epochs
        self.intention_dropout, self.pathway_reset, self.fast_reset = (
            float(intention_dropout),
            float(pathway_reset),
            float(fast_reset),
        )
        self.pathway_swap = float(pathway_swap)
        self.sequence_chain = float(sequence_chain)
        names = [n for n, _ in self.named_parameters()]
        for name, scale in (lr_scales or {}).items():
            if not any(_matches(name, n) for n in names):
                raise ValueError(
                    f"model.lr_scales: no parameter named {name!r} nor under it; expected a parameter name or "
                    "module prefix, e.g. network.k_v2p or network.visual"
                )
            if not (scale > 0 and scale < float("inf")):
                raise ValueError(f"model.lr_scales.{name} must be a finite number > 0, got {scale}")
        self.lr_scales = {k: float(v) for k, v in (lr_scales or {}).items()}
        layers = recognition_layers or list(SLOW_LAYERS)
        per_modality = layers if isinstance(layers, dict) else {"vision": layers, "motor": layers}
        for modality, chosen in per_modality.items():
            if modality not in ("vision", "motor") or not chosen or any(k not in LAYERS for k in chosen):
                raise ValueError(
                    f"model.recognition_layers: {modality!r}: {chosen!r} is not valid; expected a non-empty list "
                    f"of {list(LAYERS)}, or a mapping from 'vision' / 'motor' to such lists"
                )
        self.recognition_layers = layers
        self._recognition: dict[str, RecognitionTarget] | None = None
        self._subspace: StateSubspace | None = None  # for ers.subspace, from the training sequences at test start
        self._test_rows: list[tuple[int, dict[str, dict[str, float]]]] = []  # per test sequence, this process's

    @classmethod
    def from_datamodule(cls, datamodule: Any, **kwargs: Any) -> PVMDNNModule:
        """A module whose data-decided sizes come from ``datamodule.model_sizes()``.

        ``PVMDNNModule.from_datamodule(dm, ers={"window": 30}, motor_weight=50.0)``: the image size,
        joints, softmax units, number of training sequences and the codec are read from the data (as
        ``scripts/fit.py`` links them), every other argument is given as for the constructor.
        """
        sizes = datamodule.model_sizes()
        clash = sorted(set(sizes) & set(kwargs))
        if clash:
            raise ValueError(f"from_datamodule: {clash} come from the data; do not pass them")
        return cls(**sizes, **kwargs)

    # ------------------------------------------------------------------ closed-loop pass
    @staticmethod
    def _check_aid_pathways(aid_pathways: str | dict[str, str]) -> str | dict[str, str]:
        if isinstance(aid_pathways, dict):
            unknown = [a for a in aid_pathways if a not in AIDS]
            if unknown:
                raise ValueError(f"model.aid_pathways: unknown aids {unknown}; expected some of {list(AIDS)}")
            for aid, pathways in aid_pathways.items():
                if pathways not in AID_PATHWAYS:
                    raise ValueError(f"model.aid_pathways.{aid} must be one of {list(AID_PATHWAYS)}, got {pathways!r}")
            return dict(aid_pathways)
        if aid_pathways not in AID_PATHWAYS:
            raise ValueError(f"model.aid_pathways must be one of {list(AID_PATHWAYS)}, got {aid_pathways!r}")
        return aid_pathways

    def pathways_for(self, aid: str) -> str:
        """``"both"``, ``"visual"`` or ``"proprioceptive"``: the pathway(s) that ``aid`` acts on (``aid_pathways``)."""
        if isinstance(self.aid_pathways, dict):
            return self.aid_pathways.get(aid, "both")
        return self.aid_pathways

    def closed_loop(
        self,
        batch: dict[str, Tensor],
        record: tuple[str, ...] | str = (),
        teacher_forcing: float = 0.0,
        intention_dropout: float = 0.0,
        pathway_reset: float = 0.0,
        fast_reset: float = 0.0,
        pathway_swap: float = 0.0,
    ) -> Rollout:
        """Closed-loop rollout of a batch from its learned initial states (the training pass).

        ``batch["vision"]`` (B, L, H, W), ``batch["motor"]`` (B, L, D, S), ``batch["idxd"]`` (B,);
        returns predictions for frames 1..L-1, (B, L-1, ...). ``teacher_forcing`` is β of
        :meth:`PVMDNN.rollout` (0: pure closed loop); ``intention_dropout`` the probability that a
        sequence starts one pathway from neutral states, ``pathway_reset`` / ``fast_reset`` the
        probabilities that one pathway / its fast and middle layers are reset mid-sequence, and
        ``pathway_swap`` that one pathway is swapped for another sequence's mid-sequence (see the class).
        """
        u0 = self.initial_states(batch, intention_dropout)
        vision, motor = batch["vision"], batch["motor"]
        steps, batch_size = vision.shape[1] - 1, vision.shape[0]
        swapping = pathway_swap > 0 and batch_size >= 2
        if steps >= 2 and (swapping or pathway_reset > 0 or fast_reset > 0):
            t_r = int(torch.randint(1, steps, ()))  # one reset / swap step per batch
            draw = torch.rand(batch_size, device=vision.device)  # one draw r per sequence, shared by the aids
            swap, source, reset = {}, None, {}
            if swapping:
                swap = self.drop_intentions(
                    u0, pathway_swap, return_masks=True, pathways=self.pathways_for("pathway_swap"), draw=draw
                )
                # A reset acts on the other sequences only (__init__ checks: another pathway, p_swap + p_reset <= 1).
                draw = torch.where(draw < pathway_swap, 2.0, draw - pathway_swap)
                source = self.random_partners(batch_size, vision.device)
            if pathway_reset > 0 or fast_reset > 0:
                reset = self.drop_intentions(
                    u0, pathway_reset, return_masks=True, pathways=self.pathways_for("pathway_reset"), draw=draw
                )
                if fast_reset > 0:
                    fast = self.drop_intentions(
                        u0, fast_reset, return_masks=True, layers=FAST_LAYERS, pathways=self.pathways_for("fast_reset")
                    )
                    reset = {k: m * fast[k] for k, m in reset.items()}
            return self.network.rollout_with_reset(
                u0, steps, vision, motor, t_r, swap, record, teacher_forcing, source=source, reset=reset
            )
        return self.network.rollout(u0, steps, "closed", vision, motor, record, teacher_forcing=teacher_forcing)

    def initial_states(self, batch: dict[str, Tensor], intention_dropout: float = 0.0) -> dict[str, Tensor]:
        """The batch's learned u^0 (batch checked first), with ``intention_dropout`` applied if > 0."""
        self._check_batch(batch)
        u0 = self.network.learned_initial_internal(batch["idxd"])
        if intention_dropout > 0:
            u0 = self.drop_intentions(u0, intention_dropout, pathways=self.pathways_for("intention_dropout"))
        return u0

    @staticmethod
    def random_partners(batch_size: int, device: torch.device) -> Tensor:
        """``source`` (B,) pairing sequence b with b + k mod B, k drawn in 1..B-1: never the sequence itself."""
        shift = int(torch.randint(1, batch_size, ()))
        return swap_partners(batch_size, shift, device)

    def chained_loop(
        self,
        batch: dict[str, Tensor],
        record: tuple[str, ...] | str = (),
        teacher_forcing: float = 0.0,
        intention_dropout: float = 0.0,
    ) -> tuple[Rollout, Tensor, Tensor]:
        """Closed loop over the batch's sequences joined in pairs (the ``sequence_chain`` aid, see the class).

        Sequence b (B, L frames each) is followed by sequence b + k mod B (k drawn in 1..B-1, so never
        itself): joined frames (B, 2L-1, ...), seam at step L-1, where one pathway per sequence (drawn as
        by :meth:`drop_intentions` with p = 1 over ``aid_pathways``) takes the second sequence's learned u^0.

        Returns:
            (rollout of 2L-2 steps, visual targets (B, 2L-2, H, W), proprioceptive targets (B, 2L-2, D, S)).
        """
        vision, motor, index = batch["vision"], batch["motor"], batch["idxd"]
        batch_size, length = vision.shape[:2]
        source = self.random_partners(batch_size, vision.device)
        joined_v = torch.cat([vision, vision[source, 1:]], 1)  # (B, 2L-1, H, W)
        joined_m = torch.cat([motor, motor[source, 1:]], 1)  # (B, 2L-1, D, S)
        u0 = self.initial_states(batch, intention_dropout)  # checks the batch
        keep = self.drop_intentions(u0, 1.0, return_masks=True, pathways=self.pathways_for("sequence_chain"))
        following = self.network.learned_initial_internal(index[source])
        rollout = self.network.rollout_chained(
            u0, following, joined_v, joined_m, length - 1, keep, record, teacher_forcing
        )
        return rollout, joined_v[:, 1:], joined_m[:, 1:]

    @staticmethod
    def drop_intentions(
        u0: dict[str, Tensor],
        p: float,
        return_masks: bool = False,
        layers: tuple[str, ...] = LAYERS,
        pathways: str = "both",
        draw: Tensor | None = None,
    ) -> dict[str, Tensor]:
        """u^0 with, per sequence and with probability p, one pathway's layers set to the neutral 0.

        A draw r ~ U(0, 1) per sequence (torch's global generator, so seeded runs repeat). With
        ``pathways="both"``, r < p/2 neutralises the proprioceptive layers and p/2 <= r < p the visual ones;
        with ``"visual"`` / ``"proprioceptive"``, r < p neutralises that pathway and the other is never
        touched. Only layers in ``layers`` are touched. With ``return_masks`` the per-layer 0/1 multipliers
        (B, 1, ...) are returned instead. ``draw`` (B,) replaces the random r (to share one draw between aids).
        """
        ref = u0["PS"]
        r = torch.rand(ref.shape[0], device=ref.device) if draw is None else draw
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
            m = keep["P" if k in PROPRIO_LAYERS else "V"] | (k not in layers)
            m = m.to(x.dtype).view(-1, *([1] * (x.dim() - 1)))
            out[k] = m if return_masks else x * m
        return out

    @staticmethod
    def slow_state_activity(rollout: Rollout) -> Tensor:
        """Σ_t (mean_i (u_i^t)² of V_S + mean_i (u_i^t)² of P_S), averaged over the batch (recorded u needed)."""
        per_layer = [rollout.internal[k].pow(2).flatten(2).mean(2).sum(1) for k in SLOW_LAYERS]  # (B,) each
        return torch.stack(per_layer).sum(0).mean()

    def current_teacher_forcing(self) -> float:
        """β of this training epoch: ``teacher_forcing`` falling linearly to 0 over ``teacher_forcing_epochs``."""
        if self.teacher_forcing_epochs is None:
            return self.teacher_forcing
        return self.teacher_forcing * max(0.0, 1.0 - self.current_epoch / self.teacher_forcing_epochs)

    def _check_batch(self, batch: dict[str, Tensor]) -> None:
        v, m, idx = batch["vision"], batch["motor"], batch["idxd"]
        if v.dim() != 4 or tuple(v.shape[2:]) != self.network.image_size:
            raise ValueError(
                f"batch 'vision' must be (B, L, {self.network.image_size[0]}, "
                f"{self.network.image_size[1]}), got {tuple(v.shape)}"
            )
        want = (self.network.num_joints, self.network.softmax_units)
        if m.dim() != 4 or tuple(m.shape[2:]) != want:
            raise ValueError(f"batch 'motor' must be (B, L, {want[0]}, {want[1]}), got {tuple(m.shape)}")
        if int(idx.max()) >= self.network.num_sequences:
            raise ValueError(
                f"batch 'idxd' holds sequence index {int(idx.max())} but the model has "
                f"{self.network.num_sequences} learned initial states"
            )

    def losses(
        self,
        batch: dict[str, Tensor],
        teacher_forcing: float = 0.0,
        intention_dropout: float = 0.0,
        pathway_reset: float = 0.0,
        fast_reset: float = 0.0,
        record: tuple[str, ...] = (),
        pathway_swap: float = 0.0,
        sequence_chain: float = 0.0,
    ) -> tuple[Rollout, Tensor, Tensor]:
        """(rollout, mean E_V, mean E_P) of a batch in closed loop (with the training aids, if given)."""
        target_v, target_m = batch["vision"][:, 1:], batch["motor"][:, 1:]
        if sequence_chain > 0 and batch["vision"].shape[0] >= 2 and float(torch.rand(())) < sequence_chain:
            rollout, target_v, target_m = self.chained_loop(
                batch, record=record, teacher_forcing=teacher_forcing, intention_dropout=intention_dropout
            )
        else:
            rollout = self.closed_loop(
                batch,
                record=record,
                teacher_forcing=teacher_forcing,
                intention_dropout=intention_dropout,
                pathway_reset=pathway_reset,
                fast_reset=fast_reset,
                pathway_swap=pathway_swap,
            )
        e_v, e_p = prediction_errors(rollout, target_v, target_m)
        pixels = target_v.shape[2] * target_v.shape[3]
        e_v, e_p = reduce_errors(e_v, e_p, target_v.shape[1], pixels, self.loss_reduction)
        return rollout, e_v.mean(), e_p.mean()

    def weighted_loss(self, e_v: Tensor, e_p: Tensor) -> Tensor:
        """E = w_V E_V + w_P E_P."""
        return self.vision_weight * e_v + self.motor_weight * e_p

    def _check_finite(self, stage: str, **terms: Tensor) -> None:
        for name, value in terms.items():
            if not torch.isfinite(value).all():
                raise NonFiniteLossError(
                    f"{stage}: {name} became {value.item()} at epoch {self.current_epoch}, global step "
                    f"{self.global_step}; stopping (the last good checkpoint is kept). Try a lower "
                    "learning rate or gradient clipping (trainer.gradient_clip_val)."
                )

    # ------------------------------------------------------------------ Lightning hooks
    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        beta = self.current_teacher_forcing()
        rollout, e_v, e_p = self.losses(
            batch,
            teacher_forcing=beta,
            intention_dropout=self.intention_dropout,
            pathway_reset=self.pathway_reset,
            fast_reset=self.fast_reset,
            record=SLOW_LAYERS if self.slow_state_penalty > 0 else (),
            pathway_swap=self.pathway_swap,
            sequence_chain=self.sequence_chain,
        )
        self._check_finite("train", E_V=e_v, E_P=e_p)
        loss = self.weighted_loss(e_v, e_p)
        bs = batch["vision"].shape[0]
        if self.slow_state_penalty > 0:
            penalty = self.slow_state_penalty * self.slow_state_activity(rollout)
            loss = loss + penalty
            self.log("train/slow_state_penalty", penalty, batch_size=bs)
        if self.teacher_forcing > 0:
            self.log("train/teacher_forcing", beta, batch_size=bs)
        self.log("train/loss", loss, prog_bar=True, batch_size=bs)
        # the mean over the epoch's batches (every training sequence once): what ClosedLoopCheckpoint ranks,
        # not the last batch's train/loss, which the batch's sequences and its aid draws sway
        self.log("train/epoch_loss", loss, on_step=False, on_epoch=True, batch_size=bs, sync_dist=True)
        self.log("train/E_V", e_v, batch_size=bs)
        self.log("train/E_P", e_p, batch_size=bs)
        if batch_idx == 0 and self.current_epoch % self.image_log_every_n_epochs == 0:
            self._log_pictures("train", batch, rollout)
        return loss

    def validation_step(self, batch: dict[str, Tensor], batch_idx: int) -> None:
        _, e_v, e_p = self.losses(batch)
        self._check_finite("val", E_V=e_v, E_P=e_p)
        bs = batch["vision"].shape[0]
        self.log("val/loss", self.weighted_loss(e_v, e_p), prog_bar=True, batch_size=bs, sync_dist=True)
        self.log("val/E_V", e_v, batch_size=bs, sync_dist=True)
        self.log("val/E_P", e_p, batch_size=bs, sync_dist=True)

    def ers_references(
        self,
        train: dict[str, Tensor] | None,
        gestures: list[str] | None,
        config: ERSConfig | None = None,
        recognition_layers: list[str] | dict[str, list[str]] | None = None,
    ) -> tuple[dict[str, RecognitionTarget] | None, StateSubspace | None]:
        """What ERS and its scores take from the training sequences: the recognition targets of
        ``recognition_layers`` and the state subspace ``config`` (default ``ers_config``) asks for.

        Args:
            train: Every training sequence in one batch (``training_batch()`` of the DataModule), or ``None``
                (recognition scores are then NaN; an ERS config that needs the training runs is refused).
            gestures: Gesture type of each training sequence.
            config: ERS settings (default: the model's own).
            recognition_layers: As the model's argument (default: the model's own).
        """
        config = self.ers_config if config is None else config
        layers = self.recognition_layers if recognition_layers is None else recognition_layers
        if train is None:
            if config.needs_training_sequences:
                raise RuntimeError(
                    "ers.subspace and ers.proposals need the training sequences (a datamodule with "
                    "training_batch()) to take the state subspace and the repertoire from"
                )
            return None, None
        train = outside_inference_mode(train, self.device)
        with torch.inference_mode(False):
            recognition = recognition_targets(self.network, train, gestures, layers)
            subspace = ers_subspace(self.network, train, config)
        return recognition, subspace

    def ers_sums(
        self,
        batch: dict[str, Tensor],
        config: ERSConfig | None = None,
        recognition: dict[str, RecognitionTarget] | None = None,
        subspace: StateSubspace | None = None,
        conditions: list[str] | None = None,
        steps: int | None = None,
        progress=None,
    ) -> dict[str, dict[str, Tensor]]:
        """Experiment 2 on ``batch`` as per-sequence sums (:func:`~pvmdnn.evaluation.experiment2_sums`).

        Args:
            batch: ERS sequences: ``vision`` (B, L, H, W), ``motor`` (B, L, D, S), ``joints`` (B, L, D),
                ``labels`` (B, L).
            config: ERS settings (default: the model's ``ers_config``).
            recognition, subspace: From :meth:`ers_references` (with the same ``config``).
            conditions: Default: ``test_conditions``.
            steps: ERS time steps per sequence (default: ``test_steps``).
            progress: Passed to :meth:`~pvmdnn.ers.ErrorRegression.run`.

        Returns:
            condition -> sum -> (B,) tensor (:func:`~pvmdnn.evaluation.condition_sums`).
        """
        batch = outside_inference_mode(batch, self.device)
        with torch.inference_mode(False):
            sums, _ = experiment2_sums(
                self.network,
                self.codec,
                batch,
                self.ers_config if config is None else config,
                recognition,
                self.test_conditions if conditions is None else conditions,
                self.test_steps if steps is None else steps,
                progress,
                subspace=subspace,
            )
        return sums

    def ers_scores(
        self,
        batch: dict[str, Tensor],
        config: ERSConfig | None = None,
        recognition: dict[str, RecognitionTarget] | None = None,
        subspace: StateSubspace | None = None,
        conditions: list[str] | None = None,
        steps: int | None = None,
        progress=None,
    ) -> dict[str, dict[str, float]]:
        """Experiment 2 on ``batch`` as ``trainer.test`` scores it (:func:`~pvmdnn.evaluation.experiment2_scores`).

        Arguments as for :meth:`ers_sums`. Returns condition -> metric -> value, pooled over the batch.
        """
        sums = self.ers_sums(batch, config, recognition, subspace, conditions, steps, progress)
        return {c: scores_from_sums(s) for c, s in sums.items()}

    def on_fit_start(self) -> None:
        if not self.hparams.get("vision_bias_from_data") or self.global_step > 0 or self.trainer.ckpt_path:
            return
        dm = getattr(self.trainer, "datamodule", None)
        if dm is None or not hasattr(dm, "training_batch"):
            raise RuntimeError("model.vision_bias_from_data needs a datamodule with training_batch()")
        mean = dm.training_batch()["vision"].double().mean().clamp(-0.99, 0.99)  # v̄ over every pixel and step
        with torch.no_grad():
            self.network.visual.b_out.fill_(float(torch.atanh(mean)))

    def on_test_start(self) -> None:
        self._unlabelled_logged = False
        self.nan_reasons: dict[str, str] = {}  # metric -> why it is NaN (reported once per test run)
        self._replay_train = None
        self._test_rows = []
        dm = getattr(self.trainer, "datamodule", None)
        if dm is None or not hasattr(dm, "training_batch"):
            self._recognition, self._subspace = self.ers_references(None, None)
            return  # no training sequences to recognise: recognition scores are NaN
        train = outside_inference_mode(dm.training_batch(), self.device)
        self._replay_train = {k: train[k] for k in ("vision", "joints")}
        self._recognition, self._subspace = self.ers_references(train, dm.sequence_info["gesture"])

    def test_step(self, batch: dict[str, Tensor], batch_idx: int) -> None:
        """Experiment 2: ERS (visual / proprioceptive PE) and sensory entrainment on the test split.

        Keeps the per-sequence sums of the scores (:func:`~pvmdnn.evaluation.condition_sums`) of the
        batch's sequences; :meth:`on_test_epoch_end` pools them over every batch and process. Runs with
        gradients even under Lightning's inference mode (inputs are cloned out of it).
        """
        batch = outside_inference_mode(batch)
        length = batch["vision"].shape[1] - 1
        steps = length if self.test_steps is None else min(self.test_steps, length)
        bar = self._ers_progress_bar(batch_idx, steps)
        try:
            sums = self.ers_sums(
                batch,
                recognition=self._recognition,
                subspace=self._subspace,
                progress=(lambda t, total, err: bar.update(1)) if bar is not None else None,
            )
        finally:
            if bar is not None:
                bar.close()
        self._explain_nan({c: scores_from_sums(s) for c, s in sums.items()}, batch["labels"], steps)
        labelled = (batch["labels"] >= 0).all(1)  # (B,): recognition and the yardsticks need every step's primitive
        if not bool(labelled.all()) and not self._unlabelled_logged:
            self._unlabelled_logged = True
            rank_zero_info(
                "trainer.test: the test sequences have no 'labels' (the primitive of every step), so recognition "
                "is not scored; vision_mse and joint_rmse_deg only"
            )
        bs = batch["vision"].shape[0]
        if "index" in batch:
            index = [int(i) for i in batch["index"]]
        elif self.trainer.world_size > 1:
            raise ValueError(
                "trainer.test under DDP needs each test sequence's dataset position in batch['index'] "
                "(datamodules.SequenceDataset gives it) to leave out the distributed sampler's padding repeats"
            )
        else:
            index = list(range(len(self._test_rows), len(self._test_rows) + bs))
        rows = [{c: {k: float(v[b]) for k, v in part.items()} for c, part in sums.items()} for b in range(bs)]
        if self._replay_train is not None and bool(labelled.any()):
            keep = labelled.nonzero().squeeze(1)  # (B',)
            replay = replay_sums(self._replay_train, {k: v[keep] for k, v in batch.items()}, self.test_steps)
            for j, b in enumerate(keep.tolist()):
                rows[b] |= {name: {k: float(v[j]) for k, v in part.items()} for name, part in replay.items()}
        self._test_rows += list(zip(index, rows))

    def on_test_epoch_end(self) -> None:
        """Logs ``test/<condition>/{vision_mse, joint_rmse_deg, recognition_acc, gesture_type_acc}`` (and
        ``ers_iterations``, the mean Adam updates per step, for the ERS conditions), and,
        where every step of a test sequence carries its primitive's label, the yardsticks of
        :func:`~pvmdnn.evaluation.replay_sums` (over those sequences only) as ``test/replay/...`` and
        ``test/primitive_mean/...``.

        The scores pool over every test sequence once (:func:`~pvmdnn.evaluation.scores_from_sums`), whatever
        batches and processes the sequences were split into: under DDP every process gathers every
        process's per-sequence sums and drops the repeats with which the distributed sampler pads the
        last shard, so the scores equal those of one process.
        """
        rows = self._test_rows
        if self.trainer.world_size > 1 and torch.distributed.is_available() and torch.distributed.is_initialized():
            gathered: list[list] = [None] * torch.distributed.get_world_size()
            torch.distributed.all_gather_object(gathered, rows)
            rows = [r for part in gathered for r in part]
        unique: dict[int, dict[str, dict[str, float]]] = {}
        for index, row in sorted(rows, key=lambda r: r[0]):
            unique.setdefault(index, row)  # a padding repeat of a sequence counts once
        totals: dict[str, dict[str, float]] = {}
        for row in unique.values():  # added in dataset order, so any sharding adds alike
            for condition, sums in row.items():
                into = totals.setdefault(condition, {})
                for key, value in sums.items():
                    into[key] = into.get(key, 0.0) + value
        for condition, sums in totals.items():
            for name, value in scores_from_sums(sums).items():
                # every process holds the same value: "max" keeps it exact (a mean of the copies need not)
                self.log(f"test/{condition}/{name}", value, sync_dist=True, reduce_fx="max")
        self._test_rows = []

    def _ers_progress_bar(self, batch_idx: int, steps: int):
        """A tqdm bar over the ERS time steps of a test batch, where the trainer shows progress bars."""
        trainer = self._trainer
        if trainer is None or trainer.progress_bar_callback is None or not trainer.is_global_zero:
            return None
        from tqdm.auto import tqdm

        return tqdm(total=steps, desc=f"ERS, test batch {batch_idx}", unit="step", leave=False, dynamic_ncols=True)

    def _explain_nan(self, scores: dict[str, dict[str, float]], labels: Tensor, steps: int) -> None:
        """Say once, in one line, why a recognition score is NaN (e.g. segments shorter than the window)."""
        for condition, metrics in scores.items():
            for name in ("recognition_acc", "gesture_type_acc"):
                value = metrics.get(name)
                if value is None or value == value or name in self.nan_reasons:
                    continue
                target = self._recognition.get(condition) if isinstance(self._recognition, dict) else None
                reason = recognition_nan_reason(labels, target, self.ers_config.window, steps)
                self.nan_reasons[name] = reason or "no step could be scored"
                self.print(f"test/*/{name} is nan: {self.nan_reasons[name]}")

    def on_before_optimizer_step(self, optimizer: torch.optim.Optimizer) -> None:
        for name, p in self.named_parameters():
            if p.grad is not None and not torch.isfinite(p.grad).all():
                raise NonFiniteLossError(
                    f"train: gradient of {name} is not finite at epoch {self.current_epoch}, global step "
                    f"{self.global_step}; stopping (the last good checkpoint is kept)."
                )

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Never write a checkpoint of a broken model (the previous ones stay as they are)."""
        bad = [k for k, v in checkpoint["state_dict"].items() if v.is_floating_point() and not torch.isfinite(v).all()]
        if bad:
            raise NonFiniteLossError(
                f"refusing to save a checkpoint at epoch {self.current_epoch}: non-finite values "
                f"in {bad[:5]}; the last good checkpoints are kept"
            )

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Refuse a checkpoint of a model with other sizes, naming what differs."""
        saved = checkpoint.get("hyper_parameters", {})
        diffs = [
            f"{k}: checkpoint {saved[k]!r}, this model {self.hparams[k]!r}"
            for k in SIZE_KEYS
            if k in saved and k in self.hparams and _norm(saved[k]) != _norm(self.hparams[k])
        ]
        own = self.state_dict()
        diffs += [
            f"{k}: checkpoint shape {tuple(v.shape)}, this model {tuple(own[k].shape)}"
            for k, v in checkpoint.get("state_dict", {}).items()
            if k in own and own[k].shape != v.shape
        ]
        if diffs:
            raise ValueError("the checkpoint was made by a model of other sizes:\n  " + "\n  ".join(diffs))

    def configure_optimizers(self) -> torch.optim.Optimizer | dict[str, Any]:
        if self.lr_scales:
            by_key: dict[str | None, list[torch.nn.Parameter]] = {None: [], **{k: [] for k in self.lr_scales}}
            for name, p in self.named_parameters():
                keys = [k for k in self.lr_scales if _matches(k, name)]
                by_key[max(keys, key=len) if keys else None].append(p)
            groups = [{"params": by_key[None]}]
            groups += [{"params": by_key[k], "lr_scale": s} for k, s in self.lr_scales.items() if by_key[k]]
            optimizer = self.optimizer_factory(groups)
            for group in optimizer.param_groups:  # the factory set every group's lr; scale the chosen ones
                group["lr"] = group["lr"] * group.get("lr_scale", 1.0)
        else:
            optimizer = self.optimizer_factory(self.parameters())
        if self.lr_scheduler_factory is None:
            return optimizer
        scheduler = self.lr_scheduler_factory(optimizer)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "epoch"}}

    # ------------------------------------------------------------------ pictures
    def _log_pictures(self, stage: str, batch: dict[str, Tensor], rollout: Rollout, n: int = 4) -> None:
        writer = getattr(self.logger, "experiment", None) if self.logger is not None else None
        if writer is None or not hasattr(writer, "add_image") or self.trainer.sanity_checking:
            return
        from pvmdnn.plotting import frame_grid, joint_figure

        target = batch["vision"][:n, 1:]
        writer.add_image(
            f"{stage}/frames_target_vs_predicted", frame_grid(target, rollout.vision[:n]), self.global_step
        )
        fig = joint_figure(batch["joints"][:n, 1:], self.codec.decode(rollout.motor[:n]))
        writer.add_figure(f"{stage}/joints_target_vs_predicted", fig, self.global_step)

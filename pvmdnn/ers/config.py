"""The settings of the error regression scheme (:class:`ERSConfig`) and the checks of its inputs.

Imported by both :mod:`pvmdnn.ers.engine` (the sliding-window loop) and :mod:`pvmdnn.ers.repertoire`
(subspaces, intention mixtures, proposals), which do not import each other.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

from torch import Tensor

from pvmdnn.network import LAYERS, PVMDNN

Modality = Literal["vision", "motor", "both"]
MODALITIES: tuple[str, ...] = ("vision", "motor", "both")


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _integer_at_least(key: str, value: object, low: int) -> int:
    if not _is_number(value) or not math.isfinite(value) or int(value) != value or value < low:
        raise ValueError(f"{key} must be an integer >= {low}, got {value!r}")
    return int(value)


def _check_positive(key: str, value: object) -> None:
    if not (_is_number(value) and math.isfinite(value) and value > 0):
        raise ValueError(f"{key} must be a finite number > 0, got {value!r}")


@dataclass
class ERSConfig:
    """Settings of the error regression scheme (paper, IV.B: W=30, 50 iterations, Adam lr 0.1).

    Args:
        window: Window size W (steps of the immediate past), >= 1.
        iterations: Adam updates of U_{t-W} per time step, >= 1 (the most, where ``stop_error``,
            ``stop_improvement`` or ``budget_ms`` stop them earlier).
        lr: Adam learning rate, > 0 and finite.
        modality: Which prediction error is minimised: ``"vision"`` (E_V), ``"motor"`` (E_P)
            or ``"both"`` (w_V E_V + w_P E_P). Can be overridden per batch element in
            :meth:`ErrorRegression.run`.
        vision_weight: w_V used when vision is minimised, >= 0.
        motor_weight: w_P used when proprioception is minimised, >= 0.
        keep_moments: Keep Adam's moments (and step count) across time steps, carrying them
            over when the window slides; ``False`` starts a fresh Adam at every time step. The
            authors' release builds one Adam for the whole run, i.e. ``True``
            (docs/paper_differences.md).
        betas: Adam's (β1, β2).
        window_start_activation: ``"context"`` or ``"tanh"``: activations of a window start
            s > 0 (see the module docstring); s = 0 always uses tanh(U_0).
        unobserved_first_input: ``"prediction"`` or ``"observation"``: the window's first input
            for a modality whose error is not minimised (see the module docstring).
        layers: The context layers whose window initial states U_{t-W} are optimised (the paper:
            all six). The others follow the warm-started trajectory unchanged; e.g. leaving out
            V_F and V_M keeps Adam's per-element steps from moving 15,432 visual states that
            barely affect E_P when only proprioception is observed. Either one list for every
            condition or a mapping modality -> list (``{"vision": [...], "motor": [...]}``; a
            modality left out optimises all six), so that one batch can run the two conditions
            with different layers.
        unoptimised_start: Where the window of a layer that the condition does *not* optimise
            starts: ``"carry"`` (default) warm-starts it from the previous step's trajectory,
            like the optimised ones, so that layer runs on through the whole test sequence;
            ``"neutral"`` restarts it from u = 0 at every window start s > 0, so the unobserved
            pathway is regenerated inside each window from what the optimised layers hold,
            through the lateral kernels (as a pathway started from neutral is in training with
            ``intention_dropout``, or reset mid-sequence with ``pathway_reset``). Either one value for
            every condition or a mapping modality -> value (``{"vision": "carry", "motor": "neutral"}``;
            a modality left out carries), as for ``layers``.
        start_layers: The layers optimised while the window still begins at the sequence start
            (s = 0, time steps t <= W), where every layer starts from the neutral u = 0; ``None``
            (default): the same as ``layers``. Same format as ``layers``; a modality left out
            uses its ``layers``, and each modality's list must be a subset of its ``layers``.
            E.g. ``layers: {motor: [VS, PF, PM, PS]}`` with ``start_layers: {motor: [PF, PM, PS]}``
            leaves the neutral V_S of the first window to the lateral
            kernels (which training with ``intention_dropout`` taught to start the visual pathway
            from P_S) and lets the joints' error move V_S only once the window slides.
        subspace: Layers whose U_s moves only within a learned subspace, with the number of its
            principal components K: either one mapping layer -> K for every condition
            (``{VS: 32}``) or a mapping modality -> (layer -> K) (``{motor: {VS: 32}}``; a modality
            left out moves every layer freely); ``None`` or ``{}``: none (the paper). For such a
            layer Adam updates coordinates z ∈ R^K instead of the layer's units, and the window
            starts from

                U_s = U_s^warm + Σ_{j<K} z_j · scale · σ_j e_j,

            where e_j are the principal directions of the layer's internal states u along the
            training primitives' closed-loop trajectories from their learned initial states, σ_j
            their standard deviations (a :class:`StateSubspace`, passed to
            :class:`ErrorRegression`), and U_s^warm the warm-started state. Each layer must be
            among the ones the condition optimises. Without it (the paper) Adam moves every unit
            by about ``lr`` per update, also along the many directions of V_S that barely change
            the proprioception but do change the frames it draws; in the subspace ERS on
            proprioception can only move V_S among the states the primitives use.
        subspace_scale: ``scale`` above: the step of one coordinate in standard deviations
            (Adam's steps are about ``lr`` in z), > 0.
        subspace_prior: λ >= 0, the weight of a penalty added to the window error of the
            elements that move a layer within its subspace: for each such layer

                λ · min_j ||U_s - M_j||² / Σ_d Var(M)_d,

            the squared distance from the window's initial state to the nearest M_j of the
            layer's states in the training primitives' closed-loop runs (the states the
            subspace was taken from: every primitive at every step), in units of their total
            variance. The subspace keeps U_s within the span of those states; the penalty pulls
            it towards the states themselves, a primitive at one of its phases. 0 (default): none.
            Needs ``subspace``.
        start_intentions: Whether the windows at the sequence start (s = 0, t <= W) start from
            a weighted mean of the learned intentions, the N training sequences' initial states
            U_0^(i) of every layer:

                U_0 = U_0^free + Σ_{i<N} π_i U_0^(i),   π = softmax(α),

            with the logits α ∈ R^N optimised by the same Adam (from α = 0: the mean intention)
            and U_0^free the neutral start u = 0 that ``start_layers`` move as before. Every
            layer follows the same π, so the observed modality's error chooses the intention of
            both pathways: under ERS on proprioception the joints choose V_S's intention too,
            which they pin down far less directly through the lateral kernels. All training
            sequences start from the home posture, as a test sequence does, so the learned
            intentions are the starts ERS can expect there. Once the window slides (s > 0) ERS
            carries on from the optimised trajectory as without the option. Either one value for
            every condition or a mapping modality -> value (``{motor: true}``; a modality left
            out: false). Not in the paper; default ``False``.
        proposals: Whether a sliding window (s > 0) may jump to a state of the learned
            repertoire before its Adam updates: the states u of every layer along the training
            primitives' closed-loop runs from their learned intentions (Experiment 1's
            generations, ``StateSubspace.runs``), primitive i at step p, with that run's own
            prediction of frame p as the first input of the modality not observed. Each
            candidate (i, p) is screened by how well the run's predictions of frames p+1..p+n
            match the window's observations (the same E, without rolling the network); the
            ``proposal_candidates`` best are rolled out from U_s = u_{i,p} through the window,
            and the best of them replaces the warm-started U_s where its window error is
            lower. A new primitive that starts mid-sequence is otherwise reached only by Adam
            moving the states away from the previous one. Nothing of the test sequences but
            their observed modality enters. Same format as ``start_intentions``. Not in the
            paper; default ``False``.
        proposal_candidates: How many screened candidates to roll out at each window, >= 1.
        stop_error: Convergence-aware ERS, not in the paper: an element stops its window's updates once
            its window error per observed step, E / n, is below this value (checked before each update
            after the first, so at least one runs and ``iterations`` is the most). Either one value for
            every condition or a mapping modality -> value (``{vision: 2.0, motor: 0.05}``; a modality
            left out: 0). 0 (default): never. Elements that stop are frozen (no update, no Adam moment
            change) and dropped from the window's rollouts, so the others run on as if alone.
        stop_improvement: The relative test of convergence-aware ERS: an element stops once E improved
            by at most this fraction over the last ``stop_patience`` updates,
            E^(i-k) - E^(i) <= stop_improvement · E^(i-k). Same format as ``stop_error``; 0 (default): never.
        stop_patience: k of ``stop_improvement``, >= 1.
        budget_ms: Anytime ERS, not in the paper: the most wall time, in milliseconds, of one time step's
            window optimisation (with its proposals): the updates stop once it is spent, after at least
            one. The clock is :class:`ErrorRegression`'s ``clock``. ``None`` (default): no budget.
    """

    window: int = 30
    iterations: int = 50
    lr: float = 0.1
    modality: Modality = "vision"
    vision_weight: float = 1.0
    motor_weight: float = 1.0
    keep_moments: bool = False
    betas: tuple[float, float] = (0.9, 0.999)
    window_start_activation: Literal["context", "tanh"] = "context"
    unobserved_first_input: Literal["prediction", "observation"] = "prediction"
    layers: tuple[str, ...] | dict[str, tuple[str, ...]] = LAYERS
    unoptimised_start: Literal["carry", "neutral"] | dict[str, Literal["carry", "neutral"]] = "carry"
    start_layers: tuple[str, ...] | dict[str, tuple[str, ...]] | None = None
    subspace: dict[str, int] | dict[str, dict[str, int]] | None = None
    subspace_scale: float = 1.0
    subspace_prior: float = 0.0
    start_intentions: bool | dict[str, bool] = False
    proposals: bool | dict[str, bool] = False
    proposal_candidates: int = 4
    stop_error: float | dict[str, float] = 0.0
    stop_improvement: float | dict[str, float] = 0.0
    stop_patience: int = 5
    budget_ms: float | None = None

    def __post_init__(self) -> None:
        self.window = _integer_at_least("ers.window (W)", self.window, 1)
        self.iterations = _integer_at_least("ers.iterations", self.iterations, 1)
        _check_positive("ers.lr", self.lr)
        if self.modality not in MODALITIES:
            raise ValueError(f"ers.modality must be one of {MODALITIES}, got {self.modality!r}")
        for key in ("vision_weight", "motor_weight", "subspace_prior"):
            value = getattr(self, key)
            if not (_is_number(value) and math.isfinite(value) and value >= 0):
                raise ValueError(f"ers.{key} must be a finite number >= 0, got {value!r}")
        self.betas = tuple(float(b) for b in self.betas)
        if len(self.betas) != 2 or not all(0.0 <= b < 1.0 for b in self.betas):
            raise ValueError(f"ers.betas must be two numbers in [0, 1), got {self.betas!r}")
        if self.window_start_activation not in ("context", "tanh"):
            raise ValueError(
                f"ers.window_start_activation must be 'context' or 'tanh', got {self.window_start_activation!r}"
            )
        self.layers = self._per_modality("ers.layers", self.layers, self._layer_list)
        self.unoptimised_start = self._per_modality("ers.unoptimised_start", self.unoptimised_start, self._start)
        if self.start_layers is not None:
            self.start_layers = self._per_modality("ers.start_layers", self.start_layers, self._layer_list)
            for m in MODALITIES:
                extra = [k for k in self.start_layers_for(m) if k not in self.layers_for(m)]
                if extra:
                    raise ValueError(
                        f"ers.start_layers ({m}) must be a subset of ers.layers ({m}: {list(self.layers_for(m))}): "
                        f"{extra} would be optimised at the sequence start only"
                    )
        _check_positive("ers.subspace_scale", self.subspace_scale)
        if self.subspace is not None:
            self.subspace = self._subspace_mapping(self.subspace)
            if not any(self.subspace_for(m) for m in MODALITIES):
                self.subspace = None  # {} (or {motor: {}}): none, e.g. to switch it off on the command line
            for m in MODALITIES:
                outside = [k for k in self.subspace_for(m) if k not in self.layers_for(m)]
                if outside:
                    raise ValueError(
                        f"ers.subspace ({m}) names {outside}, which ers.layers ({m}: {list(self.layers_for(m))}) "
                        "does not optimise"
                    )
        if self.subspace_prior > 0 and self.subspace is None:
            raise ValueError(
                f"ers.subspace_prior ({self.subspace_prior}) pulls the layers of ers.subspace towards their training "
                "states, but ers.subspace names none; set ers.subspace (e.g. {motor: {VS: 32}}) or subspace_prior: 0"
            )
        self.start_intentions = self._per_modality("ers.start_intentions", self.start_intentions, self._flag)
        self.proposals = self._per_modality("ers.proposals", self.proposals, self._flag)
        self.proposal_candidates = _integer_at_least("ers.proposal_candidates", self.proposal_candidates, 1)
        self.stop_error = self._per_modality("ers.stop_error", self.stop_error, self._non_negative)
        self.stop_improvement = self._per_modality("ers.stop_improvement", self.stop_improvement, self._non_negative)
        self.stop_patience = _integer_at_least("ers.stop_patience", self.stop_patience, 1)
        if self.budget_ms is not None:
            _check_positive("ers.budget_ms", self.budget_ms)
            self.budget_ms = float(self.budget_ms)
        if self.unobserved_first_input not in ("prediction", "observation"):
            raise ValueError(
                f"ers.unobserved_first_input must be 'prediction' or 'observation', got {self.unobserved_first_input!r}"
            )

    @staticmethod
    def _per_modality(key: str, value: object, check: Callable[[str, object], object]) -> object:
        """``check(key, value)``, or for a mapping modality -> value each entry's, with the modalities checked."""
        if not isinstance(value, dict):
            return check(key, value)
        bad = [m for m in value if m not in MODALITIES]
        if bad:
            raise ValueError(f"{key}: unknown modalities {bad}; expected some of {MODALITIES}")
        return {m: check(f"{key}.{m}", x) for m, x in value.items()}

    @staticmethod
    def _flag(key: str, value: object) -> bool:
        if not isinstance(value, bool):
            raise ValueError(f"{key} must be true or false, got {value!r}")
        return value

    @staticmethod
    def _non_negative(key: str, value: object) -> float:
        if not (_is_number(value) and math.isfinite(value) and value >= 0):
            raise ValueError(f"{key} must be a finite number >= 0, got {value!r}")
        return float(value)

    @staticmethod
    def _start(key: str, value: object) -> str:
        if value not in ("carry", "neutral"):
            raise ValueError(f"{key} must be 'carry' or 'neutral', got {value!r}")
        return value

    @staticmethod
    def _layer_list(key: str, layers: Sequence[str]) -> tuple[str, ...]:
        if isinstance(layers, str):
            layers = [layers]
        layers = tuple(layers)
        if not layers or any(k not in LAYERS for k in layers):
            raise ValueError(f"{key} must be a non-empty subset of {LAYERS}, got {layers!r}")
        return layers

    @staticmethod
    def _components(key: str, value: object) -> dict[str, int]:
        if not isinstance(value, dict):
            raise ValueError(
                f"{key} must map layers to numbers of principal components, e.g. {{VS: 32}}, got {value!r}"
            )
        bad = [k for k in value if k not in LAYERS]
        if bad:
            raise ValueError(f"{key}: unknown layers {bad}; expected some of {LAYERS}")
        return {k: _integer_at_least(f"{key}.{k}", n, 1) for k, n in value.items()}

    @classmethod
    def _subspace_mapping(cls, value: object) -> dict[str, int] | dict[str, dict[str, int]]:
        """``{layer: K}`` or ``{modality: {layer: K}}``, checked."""
        if isinstance(value, dict) and value and all(k in MODALITIES for k in value):
            return {m: cls._components(f"ers.subspace.{m}", x) for m, x in value.items()}
        return cls._components("ers.subspace", value)

    def subspace_for(self, modality: str) -> dict[str, int]:
        """layer -> K: the layers that ``modality``'s condition moves within their subspace (see ``subspace``)."""
        if self.subspace is None:
            return {}
        if all(k in MODALITIES for k in self.subspace):
            return dict(self.subspace.get(modality, {}))
        return dict(self.subspace)

    @property
    def subspace_components(self) -> dict[str, int]:
        """layer -> the most components any condition uses (what a :class:`StateSubspace` must hold)."""
        out: dict[str, int] = {}
        for m in MODALITIES:
            for k, n in self.subspace_for(m).items():
                out[k] = max(out.get(k, 0), n)
        return {k: out[k] for k in LAYERS if k in out}

    def layers_for(self, modality: str) -> tuple[str, ...]:
        """The layers optimised when ``modality``'s error is minimised."""
        if isinstance(self.layers, dict):
            return self.layers.get(modality, LAYERS)
        return self.layers

    def start_layers_for(self, modality: str) -> tuple[str, ...]:
        """The layers optimised when ``modality``'s error is minimised while the window starts at s = 0."""
        if self.start_layers is None:
            return self.layers_for(modality)
        if isinstance(self.start_layers, dict):
            return self.start_layers.get(modality, self.layers_for(modality))
        return self.start_layers

    def start_intentions_for(self, modality: str) -> bool:
        """Whether ``modality``'s condition starts from the learned intentions (``start_intentions``)."""
        if isinstance(self.start_intentions, dict):
            return self.start_intentions.get(modality, False)
        return self.start_intentions

    def proposals_for(self, modality: str) -> bool:
        """Whether ``modality``'s sliding windows may jump to the learned repertoire (``proposals``)."""
        if isinstance(self.proposals, dict):
            return self.proposals.get(modality, False)
        return self.proposals

    def stop_error_for(self, modality: str) -> float:
        """``stop_error`` of ``modality``'s condition (0: no absolute test)."""
        if isinstance(self.stop_error, dict):
            return self.stop_error.get(modality, 0.0)
        return self.stop_error

    def stop_improvement_for(self, modality: str) -> float:
        """``stop_improvement`` of ``modality``'s condition (0: no relative test)."""
        if isinstance(self.stop_improvement, dict):
            return self.stop_improvement.get(modality, 0.0)
        return self.stop_improvement

    @property
    def stops_early(self) -> bool:
        """Whether some condition may stop its iterations early, per element (``stop_error``, ``stop_improvement``)."""
        return any(self.stop_error_for(m) > 0 or self.stop_improvement_for(m) > 0 for m in MODALITIES)

    @property
    def uses_proposals(self) -> bool:
        """Whether some condition uses ``proposals`` (and so needs the training primitives' runs)."""
        return any(self.proposals_for(m) for m in MODALITIES)

    @property
    def needs_training_sequences(self) -> bool:
        """Whether a :class:`StateSubspace` of the training primitives must be built (``subspace`` or ``proposals``)."""
        return bool(self.subspace_components) or self.uses_proposals

    def start_for(self, modality: str) -> str:
        """``"carry"`` or ``"neutral"``: where ``modality``'s condition starts the layers it does not optimise."""
        if isinstance(self.unoptimised_start, dict):
            return self.unoptimised_start.get(modality, "carry")
        return self.unoptimised_start

    @property
    def optimised_layers(self) -> tuple[str, ...]:
        """Every layer that some modality optimises, in :data:`LAYERS` order (``start_layers`` are a subset)."""
        chosen = {k for m in MODALITIES for k in self.layers_for(m)}
        return tuple(k for k in LAYERS if k in chosen)

    def modality_weights(self, modality: str) -> tuple[float, float]:
        """(w_V, w_P) of a named condition."""
        if modality not in MODALITIES:
            raise ValueError(f"modality must be one of {MODALITIES}, got {modality!r}")
        return (
            self.vision_weight if modality in ("vision", "both") else 0.0,
            self.motor_weight if modality in ("motor", "both") else 0.0,
        )


def condition_names(w: Tensor) -> list[str]:
    """The condition of each element, from its (w_V, w_P), (B, 2): ``"vision"``, ``"motor"`` or ``"both"``."""
    return ["both" if a > 0 and b > 0 else "motor" if b > 0 else "vision" if a > 0 else "both" for a, b in w.tolist()]


def check_inputs(network: PVMDNN, vision: Tensor, motor: Tensor) -> tuple[int, int]:
    """(B, T) of observed frames V̄ (B, T, H, W) and softmax codes P̄ (B, T, D, S) that fit ``network``."""
    if vision.dim() != 4 or tuple(vision.shape[2:]) != network.image_size:
        raise ValueError(
            f"vision must be (B, T, {network.image_size[0]}, {network.image_size[1]}), got {tuple(vision.shape)}"
        )
    want = (network.num_joints, network.softmax_units)
    if motor.dim() != 4 or tuple(motor.shape[2:]) != want:
        raise ValueError(f"motor must be (B, T, {want[0]}, {want[1]}), got {tuple(motor.shape)}")
    if vision.shape[:2] != motor.shape[:2]:
        raise ValueError(f"vision and motor disagree on (B, T): {tuple(vision.shape[:2])} vs {tuple(motor.shape[:2])}")
    return vision.shape[0], vision.shape[1]

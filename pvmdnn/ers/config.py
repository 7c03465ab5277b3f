"""The settings of the error regression scheme (:class:`ERSConfig`) and the checks of its inputs.

:class:`ERSConfig` holds the paper's settings flat (W, iterations, Adam's lr and betas, the condition and
its weights w_V, w_P) and one optional :class:`ERSExtensions` object, ``extensions``, with every option
beyond the paper; ``None`` (the default) is the paper's plain ERS.

Imported by both :mod:`pvmdnn.ers.engine` (the sliding-window loop) and :mod:`pvmdnn.ers.repertoire`
(subspaces, intention mixtures, proposals), which do not import each other.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from dataclasses import replace as dataclass_replace
from typing import Literal

from torch import Tensor

from pvmdnn.network import LAYERS, PVMDNN

Modality = Literal["vision", "motor", "both"]
MODALITIES: tuple[str, ...] = ("vision", "motor", "both")
#: The prefix of ERSConfig's key paths in error messages.
PREFIX = "model.ers"


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _integer_at_least(key: str, value: object, low: int) -> int:
    if not _is_number(value) or not math.isfinite(value) or int(value) != value or value < low:
        raise ValueError(f"{key} must be an integer >= {low}, got {value!r}")
    return int(value)


def _check_positive(key: str, value: object) -> None:
    if not (_is_number(value) and math.isfinite(value) and value > 0):
        raise ValueError(f"{key} must be a finite number > 0, got {value!r}")


#: Extension keys set per condition: at the ``extensions`` level (every condition) or in a condition's block.
CONDITION_KEYS: tuple[str, ...] = (
    "layers",
    "start_layers",
    "unoptimised_start",
    "subspace",
    "start_intentions",
    "proposals",
    "stop_error",
    "stop_improvement",
)
#: Extension keys that hold for every condition (only at the ``extensions`` level).
SHARED_KEYS: tuple[str, ...] = (
    "subspace_scale",
    "subspace_prior",
    "proposal_candidates",
    "keep_moments",
    "stop_patience",
    "budget_ms",
)
#: What a condition uses where neither its block nor the ``extensions`` level sets a key (the paper's ERS).
CONDITION_DEFAULTS: dict[str, object] = {
    "layers": LAYERS,
    "start_layers": None,  # the condition's layers
    "unoptimised_start": "carry",
    "subspace": {},
    "start_intentions": False,
    "proposals": False,
    "stop_error": 0.0,
    "stop_improvement": 0.0,
}


@dataclass
class ConditionExtensions:
    """The extensions of one condition (ERS on vision, on the joints, or on both), beyond the paper.

    Every key left ``None`` takes the value at the ``extensions`` level, and where that is ``None`` too, the
    paper's (all six layers optimised, no subspace, neutral starts, no proposals, no early stop).

    Args:
        layers: The context layers whose window initial states U_{t-W} ERS optimises (the paper: all six).
            The others follow the warm-started trajectory unchanged; e.g. leaving out V_F and V_M keeps Adam's
            per-element steps from moving 15,432 visual states that barely affect E_P when only proprioception
            is observed.
        start_layers: The layers optimised while the window still begins at the sequence start (s = 0, time
            steps t <= W), where every layer starts from the neutral u = 0; a subset of ``layers`` (default:
            ``layers``). E.g. ``layers: [VS, PF, PM, PS]`` with ``start_layers: [PF, PM, PS]`` leaves the
            neutral V_S of the first window to the lateral kernels and lets the joints' error move V_S only once
            the window slides.
        unoptimised_start: Where the window of a layer the condition does not optimise starts: ``"carry"``
            warm-starts it from the previous step's trajectory, like the optimised ones; ``"neutral"`` restarts
            it from u = 0 at every window start s > 0, so the unobserved pathway is regenerated inside each
            window from what the optimised layers hold, through the lateral kernels.
        subspace: Layers whose U_s moves only within a learned subspace, mapped to the number K of principal
            components (e.g. ``{VS: 32}``; ``{}``: none). For such a layer Adam updates coordinates z ∈ R^K
            instead of the layer's units, and the window starts from

                U_s = U_s^warm + Σ_{j<K} z_j · scale · σ_j e_j,

            where e_j are the principal directions of the layer's states u along the training primitives'
            closed-loop runs from their learned initial states, σ_j their standard deviations
            (:class:`~pvmdnn.ers.repertoire.StateSubspace`) and U_s^warm the warm-started state. Each layer
            must be among the condition's ``layers``.
        start_intentions: Whether the windows at the sequence start (s = 0, t <= W) start from a weighted
            mean of the learned intentions, the N training sequences' initial states U_0^(i):

                U_0 = U_0^free + Σ_{i<N} π_i U_0^(i),   π = softmax(α),

            with the logits α ∈ R^N optimised by the same Adam (from α = 0: the mean intention) and U_0^free
            the neutral start that ``start_layers`` move. Every layer follows the same π, so the observed
            modality's error chooses the intention of both pathways.
        proposals: Whether a sliding window (s > 0) may jump, before its Adam updates, to a state of the
            learned repertoire: the states u along the training primitives' closed-loop runs, primitive i at
            step p, with that run's own prediction of frame p as the first input of the modality not observed.
            Each candidate (i, p) is screened by how well the run's predictions match the window's
            observations; the ``proposal_candidates`` best are rolled out through the window, and the best
            replaces the warm-started U_s where its window error is lower.
        stop_error: Convergence-aware ERS: an element stops its window's updates once its window error per
            observed step, E / n, is below this value (checked before each update after the first, so at least
            one runs and ``iterations`` is the most); 0: never. A stopped element is frozen (no update, no Adam
            moment change) and left out of the window's later rollouts.
        stop_improvement: The relative test of convergence-aware ERS: an element stops once E improved by at
            most this fraction over the last ``stop_patience`` updates, E^(i-k) - E^(i) <= stop_improvement ·
            E^(i-k); 0: never.
    """

    layers: list[str] | None = None
    start_layers: list[str] | None = None
    unoptimised_start: Literal["carry", "neutral"] | None = None
    subspace: dict[str, int] | None = None
    start_intentions: bool | None = None
    proposals: bool | None = None
    stop_error: float | None = None
    stop_improvement: float | None = None


@dataclass
class ERSExtensions(ConditionExtensions):
    """Every ERS option beyond the paper; ``ERSConfig.extensions = None`` is the paper's plain ERS.

    The keys of :class:`ConditionExtensions` set here hold for every condition; a condition's block
    (``vision``, ``motor``, ``both``) sets them for that condition alone and wins over this level.

    Args:
        vision: The extensions of ERS on vision (w_V > 0, w_P = 0); ``None``: this level's.
        motor: The extensions of ERS on the joints (w_V = 0, w_P > 0).
        both: The extensions of ERS on both modalities.
        subspace_scale: ``scale`` of ``subspace``: the step of one coordinate in standard deviations (Adam's
            steps are about ``lr`` in z), > 0.
        subspace_prior: λ >= 0, the weight of a penalty λ · min_j ||U_s - M_j||² / Σ_d Var(M)_d added to the
            window error of the elements that move a layer within its subspace: the squared distance from the
            window's initial state to the nearest M_j of the layer's states in the training primitives'
            closed-loop runs, in units of their total variance. 0: none; needs ``subspace``.
        proposal_candidates: How many screened candidates ``proposals`` rolls out at each window, >= 1.
        keep_moments: Keep Adam's moments (and step count) across time steps, carrying them over when the
            window slides; ``False`` (default) starts a fresh Adam at every time step. The authors' release
            builds one Adam for the whole run, i.e. ``True`` (docs/paper_differences.md).
        stop_patience: k of ``stop_improvement``, >= 1.
        budget_ms: Anytime ERS: the most wall time, in milliseconds, of one time step's window optimisation
            (with its proposals), a deadline: no update runs that the slowest update of the step so far says
            would overrun it; the first update always runs. The clock is
            :class:`~pvmdnn.ers.engine.ErrorRegression`'s ``clock``. ``None`` (default): no budget.
    """

    vision: ConditionExtensions | None = None
    motor: ConditionExtensions | None = None
    both: ConditionExtensions | None = None
    subspace_scale: float = 1.0
    subspace_prior: float = 0.0
    proposal_candidates: int = 4
    keep_moments: bool = False
    stop_patience: int = 5
    budget_ms: float | None = None


PAPER_KEYS: tuple[str, ...] = (
    "window",
    "iterations",
    "lr",
    "modality",
    "vision_weight",
    "motor_weight",
    "betas",
    "window_start_activation",
    "unobserved_first_input",
)
#: Keys of an ERS mapping in the flat layout of earlier versions, where every option sat beside the paper's.
LEGACY_KEYS: tuple[str, ...] = CONDITION_KEYS + SHARED_KEYS


def upgrade_mapping(mapping: Mapping[str, object]) -> dict[str, object]:
    """An ERS mapping in the flat layout of earlier versions rewritten into :class:`ERSConfig`'s layout.

    The flat layout had every option beside the paper's settings, each either one value for every condition
    (``layers: [VS, PS]``, ``subspace: {VS: 32}``) or a mapping condition -> value (``layers: {motor: [...]}``,
    ``subspace: {motor: {VS: 32}}``, a condition left out: the paper's). One value goes to the ``extensions``
    level, a per-condition value to that condition's block; ``None`` values are dropped. A mapping already in
    the new layout is returned as it is (copied).
    """
    out = {k: v for k, v in mapping.items() if k not in LEGACY_KEYS}
    old = {k: v for k, v in mapping.items() if k in LEGACY_KEYS and v is not None}
    if not old:
        return out
    ext = dict(out.get("extensions") or {})
    for key, value in old.items():
        per_condition = (
            key in CONDITION_KEYS and isinstance(value, Mapping) and bool(value) and all(m in MODALITIES for m in value)
        )
        if per_condition:
            for m, x in value.items():
                ext[m] = {**(ext.get(m) or {}), key: x}
        else:
            ext[key] = list(value) if isinstance(value, tuple) else value
    out["extensions"] = ext
    return out


@dataclass
class ERSConfig:
    """Settings of the error regression scheme (paper, IV.B: W=30, 50 iterations, Adam lr 0.1).

    The paper's settings are flat; every option beyond the paper sits in one ``extensions`` object
    (:class:`ERSExtensions`), ``None`` by default: the paper's plain ERS. In YAML
    (``model.init_args.ers``)::

        ers:
          window: 25
          iterations: 10
          lr: 0.1
          extensions:                    # beyond the paper; leave out for the paper's ERS
            start_intentions: true       # a key here holds for every condition ...
            vision:                      # ... a condition's block (vision, motor, both) for that one
              layers: [VF, VM, VS]
            motor:
              layers: [VS, PF, PM, PS]
              start_layers: [PF, PM, PS]
              subspace: {VS: 32, PM: 8, PS: 6}
              proposals: true
            subspace_scale: 2.0          # keys shared by every condition
            subspace_prior: 1.0

    The per-condition keys are :class:`ConditionExtensions`'; a condition resolves each from its block, else
    the ``extensions`` level, else the paper's (``layers_for``, ``subspace_for``, ... and :meth:`resolved`).
    From Python, ``extensions`` (and its condition blocks) may be mappings, and :meth:`from_mapping` also
    reads the flat layout of earlier versions (``layers: {motor: [...]}`` beside ``window``).

    Args:
        window: Window size W (steps of the immediate past), >= 1.
        iterations: Adam updates of U_{t-W} per time step, >= 1 (the most, where the extensions
            ``stop_error``, ``stop_improvement`` or ``budget_ms`` stop them earlier).
        lr: Adam learning rate, > 0 and finite.
        modality: Which prediction error is minimised: ``"vision"`` (E_V), ``"motor"`` (E_P)
            or ``"both"`` (w_V E_V + w_P E_P). Can be overridden per batch element in
            :meth:`~pvmdnn.ers.engine.ErrorRegression.run`.
        vision_weight: w_V used when vision is minimised, >= 0.
        motor_weight: w_P used when proprioception is minimised, >= 0.
        betas: Adam's (β1, β2).
        window_start_activation: ``"context"`` or ``"tanh"``: activations of a window start
            s > 0 (see :mod:`pvmdnn.ers.engine`); s = 0 always uses tanh(U_0).
        unobserved_first_input: ``"prediction"`` or ``"observation"``: the window's first input
            for a modality whose error is not minimised (see :mod:`pvmdnn.ers.engine`).
        extensions: Every option beyond the paper (:class:`ERSExtensions`); ``None`` (default): none.
    """

    window: int = 30
    iterations: int = 50
    lr: float = 0.1
    modality: Modality = "vision"
    vision_weight: float = 1.0
    motor_weight: float = 1.0
    betas: tuple[float, float] = (0.9, 0.999)
    window_start_activation: Literal["context", "tanh"] = "context"
    unobserved_first_input: Literal["prediction", "observation"] = "prediction"
    extensions: ERSExtensions | None = None

    @classmethod
    def from_mapping(cls, mapping: Mapping[str, object]) -> ERSConfig:
        """An ERSConfig from a mapping in the current layout or the flat layout of earlier versions."""
        if not isinstance(mapping, Mapping):
            raise TypeError(f"{PREFIX} must be a mapping of ERSConfig's keys, got {type(mapping).__name__}")
        data = upgrade_mapping(mapping)
        unknown = sorted(k for k in data if k not in {f.name for f in fields(cls)})
        if unknown:
            raise ValueError(f"{PREFIX}: unknown keys {unknown}; expected some of {[f.name for f in fields(cls)]}")
        return cls(**data)

    def __setstate__(self, state: dict) -> None:
        """Unpickle, also an ERSConfig of an earlier version (flat options) from an old checkpoint."""
        if any(k in state for k in LEGACY_KEYS):
            state = type(self).from_mapping(state).__dict__
        self.__dict__.update(state)

    def replace(self, **changes: object) -> ERSConfig:
        """A copy with keys replaced: the paper's settings by name, extension keys in the ``extensions`` object.

        An extension key's value replaces that key for every condition (its condition blocks are cleared), or,
        as a mapping condition -> value (the flat layout of earlier versions), for the conditions named, the
        others taking the paper's. E.g. ``config.replace(window=10, stop_improvement=0.05)``.
        """
        paper = {k: v for k, v in changes.items() if k not in LEGACY_KEYS}
        old = {k: v for k, v in changes.items() if k in LEGACY_KEYS}
        if not old:
            return dataclass_replace(self, **paper)
        ext = paper.pop("extensions", self.extensions)
        if isinstance(ext, Mapping):
            ext = ERSConfig(extensions=ext).extensions
        ext = ERSExtensions() if ext is None else dataclass_replace(ext)
        for key in old:
            setattr(ext, key, None if key in CONDITION_KEYS else getattr(ERSExtensions, key))
            if key in CONDITION_KEYS:
                for m in MODALITIES:
                    block = getattr(ext, m)
                    if block is not None and getattr(block, key) is not None:
                        setattr(ext, m, dataclass_replace(block, **{key: None}))
        new = upgrade_mapping({"extensions": _as_mapping(ext), **old})["extensions"]
        return dataclass_replace(self, extensions=new, **paper)

    def extensions_mapping(self) -> dict[str, object] | None:
        """``extensions`` as a plain mapping of the keys set (lists for layers), as in YAML; ``None`` without."""
        if self.extensions is None:
            return None
        return _plain(_as_mapping(self.extensions))

    # ------------------------------------------------------------------ checks
    def __post_init__(self) -> None:
        self.window = _integer_at_least(f"{PREFIX}.window (W)", self.window, 1)
        self.iterations = _integer_at_least(f"{PREFIX}.iterations", self.iterations, 1)
        _check_positive(f"{PREFIX}.lr", self.lr)
        if self.modality not in MODALITIES:
            raise ValueError(f"{PREFIX}.modality must be one of {MODALITIES}, got {self.modality!r}")
        for key in ("vision_weight", "motor_weight"):
            _non_negative(f"{PREFIX}.{key}", getattr(self, key))
        self.betas = tuple(float(b) for b in self.betas)
        if len(self.betas) != 2 or not all(0.0 <= b < 1.0 for b in self.betas):
            raise ValueError(f"{PREFIX}.betas must be two numbers in [0, 1), got {self.betas!r}")
        if self.window_start_activation not in ("context", "tanh"):
            raise ValueError(
                f"{PREFIX}.window_start_activation must be 'context' or 'tanh', got {self.window_start_activation!r}"
            )
        if self.unobserved_first_input not in ("prediction", "observation"):
            raise ValueError(
                f"{PREFIX}.unobserved_first_input must be 'prediction' or 'observation', "
                f"got {self.unobserved_first_input!r}"
            )
        self.extensions = _check_extensions(self.extensions)
        for m in MODALITIES:
            layers = self.layers_for(m)
            extra = [k for k in self.start_layers_for(m) if k not in layers]
            if extra:
                raise ValueError(
                    f"{self.key_of(m, 'start_layers')} ({m}) must be a subset of {self.key_of(m, 'layers')} "
                    f"({m}: {list(layers)}): {extra} would be optimised at the sequence start only"
                )
            outside = [k for k in self.subspace_for(m) if k not in layers]
            if outside:
                raise ValueError(
                    f"{self.key_of(m, 'subspace')} ({m}) names {outside}, which {self.key_of(m, 'layers')} "
                    f"({m}: {list(layers)}) does not optimise"
                )
        if self.subspace_prior > 0 and not self.subspace_components:
            raise ValueError(
                f"{PREFIX}.extensions.subspace_prior ({self.subspace_prior}) pulls the layers of the subspace "
                f"towards their training states, but no condition has a subspace; set {PREFIX}.extensions.motor."
                "subspace (e.g. {VS: 32}) or subspace_prior: 0"
            )

    # ------------------------------------------------------------------ per condition
    def setting(self, modality: str, key: str) -> object:
        """``key`` of ``modality``'s condition as set: its block's, else the ``extensions`` level's, else the
        paper's (``start_layers``: ``None``, the condition's layers)."""
        return self._get(modality, key)

    def _get(self, modality: str, key: str) -> object:
        """``key`` of ``modality``'s condition: its block's, else the ``extensions`` level's, else the paper's."""
        ext = self.extensions
        if ext is not None:
            block = getattr(ext, modality)
            if block is not None and getattr(block, key) is not None:
                return getattr(block, key)
            if getattr(ext, key) is not None:
                return getattr(ext, key)
        return CONDITION_DEFAULTS[key]

    def key_of(self, modality: str, key: str) -> str:
        """The key path that sets ``key`` for ``modality``'s condition (for messages)."""
        ext = self.extensions
        block = None if ext is None else getattr(ext, modality)
        if block is not None and getattr(block, key) is not None:
            return f"{PREFIX}.extensions.{modality}.{key}"
        return f"{PREFIX}.extensions.{key}"

    def _shared(self, key: str) -> object:
        return getattr(ERSExtensions if self.extensions is None else self.extensions, key)

    def layers_for(self, modality: str) -> tuple[str, ...]:
        """The layers optimised when ``modality``'s error is minimised (``layers``; the paper: all six)."""
        return tuple(self._get(modality, "layers"))

    def start_layers_for(self, modality: str) -> tuple[str, ...]:
        """The layers optimised when ``modality``'s error is minimised while the window starts at s = 0."""
        chosen = self._get(modality, "start_layers")
        return self.layers_for(modality) if chosen is None else tuple(chosen)

    def start_for(self, modality: str) -> str:
        """``"carry"`` or ``"neutral"``: where ``modality``'s condition starts the layers it does not optimise."""
        return self._get(modality, "unoptimised_start")

    def subspace_for(self, modality: str) -> dict[str, int]:
        """layer -> K: the layers that ``modality``'s condition moves within their subspace (``subspace``)."""
        return dict(self._get(modality, "subspace"))

    def start_intentions_for(self, modality: str) -> bool:
        """Whether ``modality``'s condition starts from the learned intentions (``start_intentions``)."""
        return self._get(modality, "start_intentions")

    def proposals_for(self, modality: str) -> bool:
        """Whether ``modality``'s sliding windows may jump to the learned repertoire (``proposals``)."""
        return self._get(modality, "proposals")

    def stop_error_for(self, modality: str) -> float:
        """``stop_error`` of ``modality``'s condition (0: no absolute test)."""
        return self._get(modality, "stop_error")

    def stop_improvement_for(self, modality: str) -> float:
        """``stop_improvement`` of ``modality``'s condition (0: no relative test)."""
        return self._get(modality, "stop_improvement")

    def resolved(self) -> dict[str, object]:
        """Every setting as a condition uses it: the paper's keys, the shared extension keys, and per condition
        (``vision``, ``motor``, ``both``) each key of :class:`ConditionExtensions`. Equal for equal ERS."""
        out: dict[str, object] = {k: getattr(self, k) for k in PAPER_KEYS}
        out |= {k: self._shared(k) for k in SHARED_KEYS}
        for m in MODALITIES:
            out[m] = {
                "layers": self.layers_for(m),
                "start_layers": self.start_layers_for(m),
                "unoptimised_start": self.start_for(m),
                "subspace": self.subspace_for(m),
                "start_intentions": self.start_intentions_for(m),
                "proposals": self.proposals_for(m),
                "stop_error": self.stop_error_for(m),
                "stop_improvement": self.stop_improvement_for(m),
            }
        return out

    # ------------------------------------------------------------------ shared extension keys
    @property
    def subspace_scale(self) -> float:
        """``extensions.subspace_scale`` (1 without extensions)."""
        return self._shared("subspace_scale")

    @property
    def subspace_prior(self) -> float:
        """``extensions.subspace_prior`` (0: none)."""
        return self._shared("subspace_prior")

    @property
    def proposal_candidates(self) -> int:
        """``extensions.proposal_candidates``."""
        return self._shared("proposal_candidates")

    @property
    def keep_moments(self) -> bool:
        """``extensions.keep_moments`` (``False``: a fresh Adam at every time step)."""
        return self._shared("keep_moments")

    @property
    def stop_patience(self) -> int:
        """``extensions.stop_patience``."""
        return self._shared("stop_patience")

    @property
    def budget_ms(self) -> float | None:
        """``extensions.budget_ms`` (``None``: no time budget)."""
        return self._shared("budget_ms")

    # ------------------------------------------------------------------ derived
    @property
    def subspace_components(self) -> dict[str, int]:
        """layer -> the most components any condition uses (what a :class:`StateSubspace` must hold)."""
        out: dict[str, int] = {}
        for m in MODALITIES:
            for k, n in self.subspace_for(m).items():
                out[k] = max(out.get(k, 0), n)
        return {k: out[k] for k in LAYERS if k in out}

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


def _as_mapping(ext: ConditionExtensions) -> dict[str, object]:
    """The keys set of an extensions object (not ``None``, a shared key not at its default), blocks as mappings."""
    out = {}
    for f in fields(ext):
        value = getattr(ext, f.name)
        if isinstance(value, ConditionExtensions):
            value = _as_mapping(value)
        if value is not None and not (f.name in SHARED_KEYS and value == f.default):
            out[f.name] = value
    return out


def _plain(value: object) -> object:
    """Tuples as lists, in nested mappings too (what YAML and JSON write)."""
    if isinstance(value, Mapping):
        return {k: _plain(x) for k, x in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(x) for x in value]
    return value


def _check_extensions(ext: object) -> ERSExtensions | None:
    """``ERSConfig.extensions`` checked, with mappings made into :class:`ERSExtensions` / ConditionExtensions."""
    path = f"{PREFIX}.extensions"
    if ext is None:
        return None
    ext = _to_dataclass(path, ext, ERSExtensions)
    for m in MODALITIES:
        block = getattr(ext, m)
        if block is not None:
            block = _to_dataclass(f"{path}.{m}", block, ConditionExtensions)
            setattr(ext, m, _check_condition(f"{path}.{m}", block))
    _check_condition(path, ext)
    ext.subspace_scale = _positive(f"{path}.subspace_scale", ext.subspace_scale)
    ext.subspace_prior = _non_negative(f"{path}.subspace_prior", ext.subspace_prior)
    ext.proposal_candidates = _integer_at_least(f"{path}.proposal_candidates", ext.proposal_candidates, 1)
    ext.keep_moments = _flag(f"{path}.keep_moments", ext.keep_moments)
    ext.stop_patience = _integer_at_least(f"{path}.stop_patience", ext.stop_patience, 1)
    if ext.budget_ms is not None:
        ext.budget_ms = _positive(f"{path}.budget_ms", ext.budget_ms)
    return ext


def _to_dataclass(path: str, value: object, cls: type) -> ConditionExtensions:
    if isinstance(value, cls):
        return dataclass_replace(value)  # a copy: the checks below normalise it in place
    if not isinstance(value, Mapping):
        raise ValueError(f"{path} must be a mapping of {cls.__name__}'s keys, got {value!r}")
    names = [f.name for f in fields(cls)]
    unknown = [k for k in value if k not in names]
    if unknown:
        raise ValueError(f"{path}: unknown keys {unknown}; expected some of {names}")
    return cls(**value)


def _check_condition(path: str, c: ConditionExtensions) -> ConditionExtensions:
    """The per-condition keys of ``c`` (a condition's block or the ``extensions`` level) checked in place."""
    if c.layers is not None:
        c.layers = _layer_list(f"{path}.layers", c.layers)
    if c.start_layers is not None:
        c.start_layers = _layer_list(f"{path}.start_layers", c.start_layers)
    if c.unoptimised_start is not None and c.unoptimised_start not in ("carry", "neutral"):
        raise ValueError(f"{path}.unoptimised_start must be 'carry' or 'neutral', got {c.unoptimised_start!r}")
    if c.subspace is not None:
        c.subspace = _components(f"{path}.subspace", c.subspace)
    for key in ("start_intentions", "proposals"):
        if getattr(c, key) is not None:
            setattr(c, key, _flag(f"{path}.{key}", getattr(c, key)))
    for key in ("stop_error", "stop_improvement"):
        if getattr(c, key) is not None:
            setattr(c, key, _non_negative(f"{path}.{key}", getattr(c, key)))
    return c


def _positive(key: str, value: object) -> float:
    _check_positive(key, value)
    return float(value)


def _flag(key: str, value: object) -> bool:
    if not isinstance(value, bool):
        raise ValueError(f"{key} must be true or false, got {value!r}")
    return value


def _non_negative(key: str, value: object) -> float:
    if not (_is_number(value) and math.isfinite(value) and value >= 0):
        raise ValueError(f"{key} must be a finite number >= 0, got {value!r}")
    return float(value)


def _layer_list(key: str, layers: Sequence[str]) -> tuple[str, ...]:
    if isinstance(layers, str):
        layers = [layers]
    layers = tuple(layers)
    if not layers or any(k not in LAYERS for k in layers):
        raise ValueError(f"{key} must be a non-empty subset of {LAYERS}, got {layers!r}")
    return layers


def _components(key: str, value: object) -> dict[str, int]:
    if not isinstance(value, Mapping):
        raise ValueError(f"{key} must map layers to numbers of principal components, e.g. {{VS: 32}}, got {value!r}")
    bad = [k for k in value if k not in LAYERS]
    if bad:
        raise ValueError(f"{key}: unknown layers {bad}; expected some of {LAYERS}")
    return {k: _integer_at_least(f"{key}.{k}", n, 1) for k, n in value.items()}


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

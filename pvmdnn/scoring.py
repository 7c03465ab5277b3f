"""Experiment 2 as ``trainer.test``, the ERS callback and ``scripts/evaluate.py`` score it, from a network.

ERS (visual / proprioceptive prediction error regressed on the window's initial states) and sensory
entrainment on test sequences, scored as per-sequence sums (:func:`~pvmdnn.evaluation.condition_sums`)
that pool over any batches and processes (:class:`TestRows`). Plain PyTorch; no Lightning import.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence

import torch
from torch import Tensor

from pvmdnn.codec import SoftmaxCodec
from pvmdnn.ers import ERSConfig, ERSResult, StateSubspace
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
from pvmdnn.network import LAYERS, PVMDNN, SLOW_LAYERS

Progress = Callable[[int, int, Tensor], None] | None
Sums = dict[str, dict[str, Tensor]]  # condition -> sum -> (B,)


def check_test_settings(
    test_conditions: list[str] | None,
    test_steps: int | None,
    recognition_layers: list[str] | dict[str, list[str]] | None,
) -> tuple[list[str], int | None, list[str] | dict[str, list[str]]]:
    """(conditions, steps, recognition layers) of ``trainer.test``, defaults filled in; errors name the key."""
    conditions = list(test_conditions or CONDITIONS)
    unknown = [c for c in conditions if c not in CONDITIONS]
    if unknown:
        raise ValueError(f"model.test_conditions: unknown {unknown}; expected some of {list(CONDITIONS)}")
    if test_steps is not None and test_steps < 1:
        raise ValueError(f"model.test_steps must be >= 1 or null, got {test_steps}")
    layers = recognition_layers or list(SLOW_LAYERS)
    per_modality = layers if isinstance(layers, dict) else {"vision": layers, "motor": layers}
    for modality, chosen in per_modality.items():
        if modality not in ("vision", "motor") or not chosen or any(k not in LAYERS for k in chosen):
            raise ValueError(
                f"model.recognition_layers: {modality!r}: {chosen!r} is not valid; expected a non-empty list "
                f"of {list(LAYERS)}, or a mapping from 'vision' / 'motor' to such lists"
            )
    return conditions, test_steps, layers


def ers_references(
    network: PVMDNN,
    train: dict[str, Tensor] | None,
    gestures: list[str] | None,
    config: ERSConfig,
    recognition_layers: list[str] | dict[str, list[str]],
    device: torch.device | str | None = None,
) -> tuple[dict[str, RecognitionTarget] | None, StateSubspace | None]:
    """What ERS and its scores take from the training sequences: the recognition targets of
    ``recognition_layers`` and the state subspace ``config`` asks for.

    Args:
        network: The trained network.
        train: Every training sequence in one batch (``training_batch()`` of the DataModule), or ``None``
            (recognition scores are then NaN; an ERS config that needs the training runs is refused).
        gestures: Gesture type of each training sequence.
        config: ERS settings.
        recognition_layers: As ``model.recognition_layers``.
        device: Where to move ``train`` (default: where it is).
    """
    if train is None:
        if config.needs_training_sequences:
            raise RuntimeError(
                "ers.extensions subspace and proposals need the training sequences (a datamodule with "
                "training_batch()) to take the state subspace and the repertoire from"
            )
        return None, None
    train = outside_inference_mode(train, device)
    with torch.inference_mode(False):
        recognition = recognition_targets(network, train, gestures, recognition_layers)
        subspace = ers_subspace(network, train, config)
    return recognition, subspace


def ers_sums(
    network: PVMDNN,
    codec: SoftmaxCodec,
    batch: dict[str, Tensor],
    config: ERSConfig,
    conditions: list[str],
    steps: int | None,
    recognition: dict[str, RecognitionTarget] | None = None,
    subspace: StateSubspace | None = None,
    progress: Progress = None,
    device: torch.device | str | None = None,
) -> Sums:
    """Experiment 2 on ``batch`` as per-sequence sums (:func:`~pvmdnn.evaluation.experiment2_sums`), with
    gradients even under Lightning's inference mode (the inputs are cloned out of it).

    Args:
        network, codec: The trained network and its softmax codec.
        batch: ERS sequences: ``vision`` (B, L, H, W), ``motor`` (B, L, D, S), ``joints`` (B, L, D),
            ``labels`` (B, L).
        config: ERS settings.
        conditions: Some of :data:`~pvmdnn.evaluation.CONDITIONS`.
        steps: ERS time steps per sequence (``None``: the whole sequence).
        recognition, subspace: From :func:`ers_references` (with the same ``config``).
        progress: Passed to :meth:`~pvmdnn.ers.ErrorRegression.run`.
        device: Where to move ``batch`` (default: where it is).

    Returns:
        condition -> sum -> (B,) tensor (:func:`~pvmdnn.evaluation.condition_sums`).
    """
    return ers_results(network, codec, batch, config, conditions, steps, recognition, subspace, progress, device)[0]


def ers_results(
    network: PVMDNN,
    codec: SoftmaxCodec,
    batch: dict[str, Tensor],
    config: ERSConfig,
    conditions: list[str],
    steps: int | None,
    recognition: dict[str, RecognitionTarget] | None = None,
    subspace: StateSubspace | None = None,
    progress: Progress = None,
    device: torch.device | str | None = None,
    record: Sequence[str] = (),
) -> tuple[Sums, dict[str, ERSResult]]:
    """:func:`ers_sums` and each condition's :class:`~pvmdnn.ers.ERSResult` (for figures and diagnostics).

    Args:
        record: Layers whose activations the results keep besides the recognition layers (e.g. ``("PF",)``).
        Others: As for :func:`ers_sums`.

    Returns:
        (condition -> sum -> (B,) tensor, condition -> ERSResult of the batch's B sequences).
    """
    batch = outside_inference_mode(batch, device)
    with torch.inference_mode(False):
        return experiment2_sums(
            network, codec, batch, config, recognition, conditions, steps, progress, record=record, subspace=subspace
        )


def ers_scores(
    network: PVMDNN, codec: SoftmaxCodec, batch: dict[str, Tensor], config: ERSConfig, *args, **kwargs
) -> dict[str, dict[str, float]]:
    """Experiment 2 on ``batch`` as ``trainer.test`` scores it: condition -> metric -> value, pooled over
    the batch. Arguments as for :func:`ers_sums`."""
    sums = ers_sums(network, codec, batch, config, *args, **kwargs)
    return {c: scores_from_sums(s) for c, s in sums.items()}


def progress_bar(description: str, steps: int):
    """A tqdm bar over ``steps`` ERS time steps (for ``progress``: ``lambda t, total, err: bar.update(1)``)."""
    from tqdm.auto import tqdm

    return tqdm(total=steps, desc=description, unit="step", leave=False, dynamic_ncols=True)


class TestRows:
    """The per-sequence sums of one test run, keyed by each sequence's dataset position.

    Scores pool over every test sequence once (:func:`~pvmdnn.evaluation.scores_from_sums`), whatever
    batches and processes the sequences were split into: :meth:`totals` drops the repeats with which a
    distributed sampler pads the last shard and adds the sums in dataset order, so any sharding adds alike.

    Args:
        train: The training sequences' ``vision`` and ``joints`` for the replay yardsticks, or ``None``.
        test_steps: Time steps scored per sequence (``None``: all).
        recognition: The recognition targets (:func:`ers_references`), to say why a recognition score is NaN.
        window: The ERS window W, likewise.
    """

    UNLABELLED = (
        "trainer.test: the test sequences have no 'labels' (the primitive of every step), so recognition "
        "is not scored; vision_mse and joint_rmse_deg only"
    )

    def __init__(
        self,
        train: dict[str, Tensor] | None = None,
        test_steps: int | None = None,
        recognition: dict[str, RecognitionTarget] | None = None,
        window: int = 0,
    ) -> None:
        self.train, self.test_steps, self.recognition, self.window = train, test_steps, recognition, window
        self.rows: list[tuple[int, dict[str, dict[str, float]]]] = []  # (dataset position, condition -> sums)
        self.nan_reasons: dict[str, str] = {}  # metric -> why it is NaN (said once per test run)
        self.unlabelled = False  # whether a sequence without labels was seen

    def add(self, batch: dict[str, Tensor], sums: Sums, index: list[int] | None = None) -> list[str]:
        """Keep the sums of ``batch``'s sequences, with the replay yardsticks where every step is labelled.

        Args:
            batch: The test batch (``labels`` (B, L), -1 where unlabelled).
            sums: :func:`ers_sums` of the batch.
            index: Each sequence's dataset position (default: the next positions after the rows so far).

        Returns:
            The notes to show, each once per test run: why a recognition score is NaN
            (``test/*/<metric> is nan: <reason>``), and :attr:`UNLABELLED` at the first unlabelled sequence.
        """
        bs, length = batch["vision"].shape[:2]
        steps = length - 1 if self.test_steps is None else min(self.test_steps, length - 1)
        scores = {c: scores_from_sums(s) for c, s in sums.items()}
        new = nan_reasons(scores, batch["labels"], self.recognition, self.window, steps, self.nan_reasons)
        self.nan_reasons |= new
        notes = [f"test/*/{name} is nan: {reason}" for name, reason in new.items()]
        labelled = (batch["labels"] >= 0).all(1)  # (B,): recognition and the yardsticks need every step's primitive
        if not bool(labelled.all()) and not self.unlabelled:
            self.unlabelled = True
            notes.append(self.UNLABELLED)
        index = list(range(len(self.rows), len(self.rows) + bs)) if index is None else index
        rows = [{c: {k: float(v[b]) for k, v in part.items()} for c, part in sums.items()} for b in range(bs)]
        if self.train is not None and bool(labelled.any()):
            keep = labelled.nonzero().squeeze(1)  # (B',)
            replay = replay_sums(self.train, {k: v[keep] for k, v in batch.items()}, self.test_steps)
            for j, b in enumerate(keep.tolist()):
                rows[b] |= {name: {k: float(v[j]) for k, v in part.items()} for name, part in replay.items()}
        self.rows += list(zip(index, rows))
        return notes

    @staticmethod
    def totals(rows: Iterable[tuple[int, dict[str, dict[str, float]]]]) -> dict[str, dict[str, float]]:
        """condition -> summed sums over ``rows`` (of every process), each dataset position counted once."""
        unique: dict[int, dict[str, dict[str, float]]] = {}
        for index, row in sorted(rows, key=lambda r: r[0]):
            unique.setdefault(index, row)  # a padding repeat of a sequence counts once
        totals: dict[str, dict[str, float]] = {}
        for row in unique.values():  # added in dataset order
            for condition, sums in row.items():
                into = totals.setdefault(condition, {})
                for key, value in sums.items():
                    into[key] = into.get(key, 0.0) + value
        return totals

    @staticmethod
    def scores(rows: Iterable[tuple[int, dict[str, dict[str, float]]]]) -> dict[str, dict[str, float]]:
        """condition -> metric -> score over ``rows`` (of every process): :meth:`totals` through
        :func:`~pvmdnn.evaluation.scores_from_sums`, as ``trainer.test`` logs them."""
        return {condition: scores_from_sums(sums) for condition, sums in TestRows.totals(rows).items()}


def nan_reasons(
    scores: dict[str, dict[str, float]],
    labels: Tensor,
    recognition: dict[str, RecognitionTarget] | None,
    window: int,
    steps: int,
    known: dict[str, str],
) -> dict[str, str]:
    """metric -> one line on why a recognition score is NaN (e.g. segments shorter than the window),
    for the NaN scores not yet in ``known``."""
    out: dict[str, str] = {}
    for condition, metrics in scores.items():
        for name in ("recognition_acc", "gesture_type_acc"):
            value = metrics.get(name)
            if value is None or value == value or name in known or name in out:
                continue
            target = recognition.get(condition) if isinstance(recognition, dict) else None
            out[name] = recognition_nan_reason(labels, target, window, steps) or "no step could be scored"
    return out

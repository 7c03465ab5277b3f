"""Scores of the live imitation (``scripts/imitate.py``): joints against the reference, lag, frames, latency.

The learner robot runs in the MuJoCo scene and executes, through its elbow servos, the joint
angles that a condition (ERS on vision, visual entrainment) predicts from the frames it sees;
the scripted imitation (the controller that made the training data) is the reference. Plain
NumPy / PyTorch: the simulation itself lives in :mod:`datamodules.simulation`.

Time convention: control step k renders frame k, the condition consumes it and predicts frame
k+1 and the proprioception P^{k+1}, whose decoded angles are the servo targets held from step k
to k+1. ``executed[k]`` is the learner's elbow angles as measured at step k (before acting).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from pvmdnn.recognition import Reference, nearest_labels, scored_mask, segment_accuracy, segment_index


@dataclass
class LagScore:
    """RMSE between executed and reference angles, at lag 0 and at the lag that minimises it.

    Attributes:
        rmse_deg: RMSE at lag 0 (degrees).
        lag_steps: ℓ minimising the RMSE of ``executed[k]`` against ``reference[k - ℓ]``; ℓ > 0:
            the executed motion trails the reference by ℓ control steps.
        lag_rmse_deg: The RMSE at that lag.
    """

    rmse_deg: float
    lag_steps: int
    lag_rmse_deg: float


def lag_score(
    executed: np.ndarray, reference: np.ndarray, start: int = 0, stop: int | None = None, max_lag: int = 10
) -> LagScore:
    """RMSE of ``executed[start:stop]`` against ``reference`` shifted by ℓ = -max_lag..max_lag steps.

    Step k of the scored span is compared with ``reference[k - ℓ]`` wherever that index exists
    (the reference outside the span is used, so a segment keeps its length under a shift).

    Args:
        executed: (T, D) angles in degrees.
        reference: (T, D) angles in degrees.
        start: First scored step.
        stop: One past the last scored step (default T).
        max_lag: Largest |ℓ| tried, >= 0.
    """
    executed, reference = np.asarray(executed, np.float64), np.asarray(reference, np.float64)
    if executed.shape != reference.shape:
        raise ValueError(f"executed {executed.shape} and reference {reference.shape} angles differ in shape")
    total = executed.shape[0]
    stop = total if stop is None else stop
    if not 0 <= start < stop <= total or max_lag < 0:
        raise ValueError(f"need 0 <= start < stop <= {total} and max_lag >= 0, got {start}, {stop}, {max_lag}")
    rmse = {}
    for lag in range(-max_lag, max_lag + 1):
        k = np.arange(max(start, lag), min(stop, total + lag))
        if k.size:
            rmse[lag] = float(np.sqrt(np.mean((executed[k] - reference[k - lag]) ** 2)))
    best = min(rmse, key=lambda lag: (rmse[lag], abs(lag)))
    return LagScore(rmse[0], best, rmse[best])


def latency_stats(ms: Sequence[float] | np.ndarray) -> dict[str, float]:
    """``median``, ``p90``, ``max`` and ``mean`` of wall times (milliseconds)."""
    x = np.asarray(ms, dtype=np.float64)
    if x.size == 0:
        return {"median": math.nan, "p90": math.nan, "max": math.nan, "mean": math.nan}
    return {
        "median": float(np.median(x)),
        "p90": float(np.percentile(x, 90)),
        "max": float(x.max()),
        "mean": float(x.mean()),
    }


def recognised_labels(reference: Reference, activations: dict[str, torch.Tensor]) -> np.ndarray:
    """Nearest training primitive of every step's states (:func:`pvmdnn.recognition.nearest_labels`).

    Args:
        reference: The training primitives' closed-loop states.
        activations: layer -> v over the steps, (T', *layer_shape) (one run, no batch axis).

    Returns:
        (T',) primitive labels.
    """
    acts = {k: x.unsqueeze(0) for k, x in activations.items()}  # (1, T', ...)
    return nearest_labels(reference, acts)[0].cpu().numpy()


def segments_of(labels: np.ndarray) -> list[tuple[int, int]]:
    """``[(start, stop), ...]``: the runs of one label (the demonstrated primitives) in (T,) labels."""
    index = segment_index(torch.as_tensor(labels).view(1, -1))[0].numpy()
    out = []
    for j in range(int(index.max()) + 1):
        steps = np.flatnonzero(index == j)
        out.append((int(steps[0]), int(steps[-1]) + 1))
    return out


def episode_scores(
    executed: np.ndarray,
    reference: np.ndarray,
    labels: np.ndarray,
    names: Sequence[str],
    frames: np.ndarray | None = None,
    predicted_frames: np.ndarray | None = None,
    recognised: np.ndarray | None = None,
    skip: int = 0,
    max_lag: int = 10,
) -> dict:
    """The scores of one run, over the whole run and per demonstrated primitive (segment).

    Args:
        executed: (T, D) the learner's measured elbow angles (degrees).
        reference: (T, D) the scripted imitation's, the same demonstration.
        labels: (T,) the demonstrated primitive of every step (indices into ``names``).
        names: The training primitives' names.
        frames: (T, H, W) the frames the learner saw.
        predicted_frames: (T-1, H, W): entry k is the prediction, made at step k, of frame k+1.
        recognised: (T-1,) the recognised primitive at steps 0..T-2 (:func:`recognised_labels`).
        skip: Steps left out of recognition at the start of every segment (the ERS window W).
        max_lag: Largest lag tried (steps).

    Returns:
        ``joint_rmse_deg``, ``lag_steps``, ``lag_rmse_deg``, ``vision_mse`` (mean squared error per
        pixel of the predicted frames), ``recognition_acc`` and ``segments``: per segment the same
        and ``primitive``, ``steps`` [start, stop) and ``recognised`` (the most frequent label over
        its scored steps). Scores a run cannot have (no network) are ``None``.
    """
    labels = np.asarray(labels)
    total = executed.shape[0]
    if labels.shape != (total,):
        raise ValueError(f"labels must be ({total},), one per step, got {labels.shape}")
    frame_err = None
    if predicted_frames is not None and frames is not None:
        frame_err = ((predicted_frames - frames[1:]) ** 2).reshape(total - 1, -1).mean(1)  # (T-1,): frame k+1
    scored = None
    if recognised is not None:
        scored = scored_mask(torch.as_tensor(labels[: total - 1]).view(1, -1), skip)[0].numpy()  # (T-1,)

    def block(start: int, stop: int) -> dict:
        lag = lag_score(executed, reference, start, stop, max_lag)
        out = {"joint_rmse_deg": lag.rmse_deg, "lag_steps": lag.lag_steps, "lag_rmse_deg": lag.lag_rmse_deg}
        frames_here = slice(max(start, 1) - 1, stop - 1)  # predictions of frames start..stop-1
        out["vision_mse"] = float(frame_err[frames_here].mean()) if frame_err is not None else None
        if recognised is not None:
            steps = np.arange(start, min(stop, total - 1))
            keep = steps[scored[steps]]
            hit = recognised[keep] == labels[keep]
            out["recognition_acc"] = float(hit.mean()) if keep.size else None
            counted = Counter(recognised[keep if keep.size else steps].tolist())
            out["recognised"] = names[counted.most_common(1)[0][0]] if counted else None
        else:
            out["recognition_acc"] = None
            out["recognised"] = None
        return out

    whole = block(0, total)
    whole.pop("recognised")
    if recognised is not None:
        acc = segment_accuracy(torch.as_tensor(recognised)[None], torch.as_tensor(labels[: total - 1])[None], skip)
        whole["recognition_acc"] = None if math.isnan(acc) else acc
    whole["segments"] = [
        {"primitive": names[int(labels[start])], "steps": [start, stop], **block(start, stop)}
        for start, stop in segments_of(labels)
    ]
    return whole

"""Scores of the paper's experiments, shared by ``trainer.test``, the callbacks and the scripts.

Experiment 1 (closed-loop generation from learned intentions) and Experiment 2 (ERS vs.
sensory entrainment, with cross-modal recall and intention recognition). Plain PyTorch.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from pvmdnn.codec import SoftmaxCodec
from pvmdnn.ers import ErrorRegression, ERSConfig, ERSResult, StateSubspace, entrain
from pvmdnn.network import LAYERS, PROPRIO_LAYERS, PVMDNN, SLOW_LAYERS, VISUAL_LAYERS, Rollout, swap_partners
from pvmdnn.recognition import (
    Reference,
    build_reference,
    gesture_accuracy,
    nearest_labels,
    scored_mask,
    segment_accuracy,
    segment_index,
    segment_offsets,
)

#: Experiment 2's four conditions: name -> (kind, modality).
CONDITIONS: dict[str, tuple[str, str]] = {
    "ers_vision": ("ers", "vision"),
    "ers_motor": ("ers", "motor"),
    "entrain_vision": ("entrain", "vision"),
    "entrain_motor": ("entrain", "motor"),
}
METRICS = ("vision_mse", "joint_rmse_deg", "recognition_acc", "gesture_type_acc")
#: The extra metric of the ERS conditions: the mean Adam updates per time step (t >= 1).
ERS_METRICS = ("ers_iterations",)


@dataclass
class RecognitionTarget:
    """What recognition compares against: the training sequences' closed-loop activations."""

    reference: Reference
    gesture_of: list[int]  # primitive label -> gesture-type id
    gesture_names: list[str]


def recognition_target(
    network: PVMDNN, train_batch: dict[str, Tensor], gestures: Sequence[str], layers: Sequence[str] = ("VS", "PS")
) -> RecognitionTarget:
    """Build the nearest-neighbour reference from a batch holding every training sequence.

    The label of a training sequence is its index ``idxd`` (the primitive), and ``gestures[i]``
    names the gesture type of primitive i.
    """
    names = sorted(set(gestures))
    gesture_of = [names.index(g) for g in gestures]
    ref = build_reference(
        network, train_batch["vision"], train_batch["motor"], train_batch["idxd"], train_batch["idxd"], layers=layers
    )
    return RecognitionTarget(ref, gesture_of, names)


def recognition_targets(
    network: PVMDNN,
    train_batch: dict[str, Tensor],
    gestures: Sequence[str],
    layers: Sequence[str] | dict[str, Sequence[str]] = SLOW_LAYERS,
) -> dict[str, RecognitionTarget]:
    """One :func:`recognition_target` per Experiment 2 condition.

    Args:
        network: The trained network.
        train_batch: Every training sequence (see :func:`recognition_target`).
        gestures: Gesture type of each primitive.
        layers: The layers whose activations are compared: one list for every condition, or a mapping
            modality -> list (``{"vision": [VF, VM, VS], "motor": [PF, PM, PS]}``) that scores the ERS and
            the entrainment condition of a modality on the same layers; a modality left out uses V_S, P_S.

    Returns:
        condition -> target (conditions with the same layers share one).
    """
    built: dict[tuple[str, ...], RecognitionTarget] = {}
    out = {}
    for condition, (_, modality) in CONDITIONS.items():
        chosen = layers.get(modality, SLOW_LAYERS) if isinstance(layers, dict) else layers
        key = tuple(chosen)
        if key not in built:
            built[key] = recognition_target(network, train_batch, gestures, key)
        out[condition] = built[key]
    return out


def ers_subspace(network: PVMDNN, train_batch: dict[str, Tensor], config: ERSConfig) -> StateSubspace | None:
    """The state subspace ``config.subspace`` asks for, from a batch holding every training sequence.

    PCA of the closed-loop generation of each training sequence from its learned initial state
    (index ``idxd``), as for the recognition reference, keeping the runs themselves when the config's
    ``proposals`` jump to them; ``None`` when the config names no subspace and no proposals.
    """
    if not config.needs_training_sequences:
        return None
    return StateSubspace.from_network(
        network,
        train_batch["vision"],
        train_batch["motor"],
        config.subspace_components,
        index=train_batch["idxd"],
        keep_runs=config.uses_proposals,
    )


def outside_inference_mode(batch: dict[str, Tensor], device: torch.device | str | None = None) -> dict[str, Tensor]:
    """Copies of a batch's tensors (on ``device``) that autograd can use even if the batch was made
    under ``torch.inference_mode`` (as Lightning's validation and test loops do)."""
    with torch.inference_mode(False):
        return {k: v.clone().to(device) if device is not None else v.clone() for k, v in batch.items()}


def vision_mse(predicted: Tensor, target: Tensor) -> float:
    """Mean squared error per pixel."""
    return float((predicted - target).pow(2).mean())


def joint_rmse_deg(codec: SoftmaxCodec, predicted_motor: Tensor, target_deg: Tensor) -> float:
    """RMSE (degrees) between the decoded predicted angles and the recorded ones."""
    angles = codec.decode(predicted_motor.detach())
    return float((angles - target_deg).pow(2).mean().sqrt())


def cross_modal_ratios(scores: dict[str, dict[str, float]]) -> dict[str, float]:
    """The paper's point in two numbers: ERS's error on the modality it never sees over entrainment's.

    ``vision_to_joints``: joints recalled by ERS on vision over visual entrainment's joint RMSE;
    ``joints_to_frames``: frames imagined by ERS on the joints over proprioceptive entrainment's frame MSE.
    Below 1, ERS recalls the unobserved modality better than entrainment. ``nan`` where a condition is missing.
    """

    def ratio(ers: str, entrain: str, metric: str) -> float:
        a, b = scores.get(ers, {}).get(metric, math.nan), scores.get(entrain, {}).get(metric, math.nan)
        return a / b if b > 0 else math.nan

    return {
        "vision_to_joints": ratio("ers_vision", "entrain_vision", "joint_rmse_deg"),
        "joints_to_frames": ratio("ers_motor", "entrain_motor", "vision_mse"),
    }


def generation_scores(
    network: PVMDNN,
    codec: SoftmaxCodec,
    batch: dict[str, Tensor],
    record: Sequence[str] = (),
    initial: dict[str, Tensor] | None = None,
) -> tuple[dict, Rollout]:
    """Experiment 1: closed-loop generation from each primitive's learned u^0 and the home input.

    Returns ``vision_mse``, ``joint_rmse_deg`` and, as a yardstick, ``mean_frame_mse`` (a predictor
    that outputs each sequence's mean frame at every step), with the rollout (recording ``record``).
    ``initial`` (layer -> (B, *shape)) replaces the learned u^0 of the batch's sequences.
    """
    vision, motor = batch["vision"], batch["motor"]
    with torch.no_grad():
        u0 = network.learned_initial_internal(batch["idxd"]) if initial is None else initial
        r = network.imagine(u0, vision[:, 0], motor[:, 0], vision.shape[1] - 1, record=tuple(record))
    target = vision[:, 1:]
    mean_frame = target.mean(1, keepdim=True).expand_as(target)
    scores = {
        "vision_mse": vision_mse(r.vision, target),
        "joint_rmse_deg": joint_rmse_deg(codec, r.motor, batch["joints"][:, 1:]),
        "mean_frame_mse": vision_mse(mean_frame, target),
    }
    return scores, r


def slow_layer_stats(rollout: Rollout, start: int) -> dict[str, dict[str, float]]:
    """How alive the slow layers are in a rollout of the training primitives, from step ``start`` on.

    For V_S and P_S (recorded in ``rollout``): ``mean_abs_u``, the mean |u| (beyond |u| ≈ 3 the
    activation 1.7159 tanh(2u/3) is flat, so the layer no longer responds to its inputs), and
    ``across_primitive_std``, the standard deviation of the activations v across the primitives, averaged
    over units and steps (0: every primitive is in the same state, which then carries no intention).
    """
    out = {}
    for k in SLOW_LAYERS:
        u = rollout.internal[k][:, start:].flatten(2)  # (B, T', N)
        v = rollout.activations[k][:, start:].flatten(2)
        out[k] = {"mean_abs_u": u.abs().mean().item(), "across_primitive_std": v.std(0).mean().item()}
    return out


def _neutral_masks(u0: dict[str, Tensor], layers: Sequence[str]) -> dict[str, Tensor]:
    """``keep`` of :meth:`PVMDNN.rollout_with_reset` that resets (or swaps) ``layers`` in every sequence."""
    return {k: x.new_zeros(x.shape[0], *([1] * (x.dim() - 1))) for k, x in u0.items() if k in layers}


def coupling_scores(
    network: PVMDNN, codec: SoftmaxCodec, batch: dict[str, Tensor], reset_step: int | None = None
) -> dict[str, float]:
    """How much each pathway's generation depends on the other's intention (what cross-modal recall needs).

    Closed-loop generation as in :func:`generation_scores`, but one pathway is neutral (u = v = 0), so
    that only the lateral V_S / P_S kernels can tell it which primitive to generate:

    - ``vision_mse_visual_neutral``: the frames when only the proprioceptive pathway starts with its
      intention (the visual one from neutral at t = 0);
    - ``joint_rmse_deg_proprio_neutral``: the joints when only the visual pathway starts with its intention;
    - ``vision_mse_visual_reset`` / ``joint_rmse_deg_proprio_reset``: the same pathway reset to neutral
      *mid-sequence*, after step t_r - 1 (:meth:`PVMDNN.rollout_with_reset`), scored on the steps from
      t_r on: it must recover the ongoing primitive from the other pathway, as ERS on one modality must
      when the observed primitive changes;
    - ``vision_mse_visual_swap`` / ``joint_rmse_deg_proprio_swap``: that pathway instead takes, at t_r, the
      state (and fed-back input) of the same pathway of the next primitive of the batch (b + 1 mod B,
      ``source`` of :meth:`PVMDNN.rollout_with_reset`), scored from t_r on against this sequence's
      targets: it must *switch* to the other pathway's primitive, as the unobserved pathway must when the
      observed primitive changes in ERS (batches of one sequence skip these keys);
    - ``vision_mse_from_reset`` / ``joint_rmse_deg_from_reset``: plain generation on those steps, for
      comparison.

    Args:
        network: The trained network.
        codec: Decodes softmax codes to degrees.
        batch: ``vision`` (B, L, H, W), ``motor`` (B, L, D, S), ``joints`` (B, L, D), ``idxd`` (B,).
        reset_step: t_r, 1 <= t_r < L - 1 (default (L - 1) // 4).
    """
    vision, motor, joints = batch["vision"], batch["motor"], batch["joints"]
    steps = vision.shape[1] - 1
    t_r = max(1, steps // 4) if reset_step is None else int(reset_step)
    with torch.no_grad():
        u0 = network.learned_initial_internal(batch["idxd"])

        def generate(neutral: tuple[str, ...]) -> Rollout:
            u = {k: torch.zeros_like(x) if k in neutral else x for k, x in u0.items()}
            return network.imagine(u, vision[:, 0], motor[:, 0], steps)

        def reset(neutral: tuple[str, ...], source: Tensor | None = None) -> Rollout:
            return network.rollout_with_reset(u0, steps, vision, motor, t_r, _neutral_masks(u0, neutral), source=source)

        visual_neutral, proprio_neutral = generate(VISUAL_LAYERS), generate(PROPRIO_LAYERS)
        visual_reset, proprio_reset, plain = reset(VISUAL_LAYERS), reset(PROPRIO_LAYERS), generate(())
        after = slice(t_r, None)  # entries t_r.. predict frames t_r+1..
        swap = {}
        if vision.shape[0] > 1:
            source = swap_partners(vision.shape[0], 1, vision.device)
            visual_swap, proprio_swap = reset(VISUAL_LAYERS, source), reset(PROPRIO_LAYERS, source)
            swap = {
                "vision_mse_visual_swap": vision_mse(visual_swap.vision[:, after], vision[:, t_r + 1 :]),
                "joint_rmse_deg_proprio_swap": joint_rmse_deg(
                    codec, proprio_swap.motor[:, after], joints[:, t_r + 1 :]
                ),
            }
    return swap | {
        "vision_mse_visual_neutral": vision_mse(visual_neutral.vision, vision[:, 1:]),
        "joint_rmse_deg_proprio_neutral": joint_rmse_deg(codec, proprio_neutral.motor, joints[:, 1:]),
        "reset_step": float(t_r),
        "vision_mse_visual_reset": vision_mse(visual_reset.vision[:, after], vision[:, t_r + 1 :]),
        "joint_rmse_deg_proprio_reset": joint_rmse_deg(codec, proprio_reset.motor[:, after], joints[:, t_r + 1 :]),
        "vision_mse_from_reset": vision_mse(plain.vision[:, after], vision[:, t_r + 1 :]),
        "joint_rmse_deg_from_reset": joint_rmse_deg(codec, plain.motor[:, after], joints[:, t_r + 1 :]),
    }


def intention_ablation(
    network: PVMDNN, codec: SoftmaxCodec, batch: dict[str, Tensor], layers: Sequence[str] = LAYERS
) -> dict[str, dict[str, float]]:
    """Which layers' learned initial states carry the intention: Experiment 1 without one layer's.

    For each layer k of ``layers``, closed-loop generation as in :func:`generation_scores`, but with
    every primitive's u_k^0 replaced by the mean of the batch's u_k^0 (the other layers keep their own).
    Where ``vision_mse`` and ``joint_rmse_deg`` hardly move, layer k's initial states do not tell the
    primitives apart for the network: it reads the primitive from the other layers, and a PCA of those
    initial states (Fig. 2c) shows whatever training left in directions the network does not use.

    Returns:
        layer -> ``vision_mse``, ``joint_rmse_deg`` of the generation without that layer's intentions.
    """
    with torch.no_grad():
        u0 = network.learned_initial_internal(batch["idxd"])
    out = {}
    for layer in layers:
        u = dict(u0)
        u[layer] = u0[layer].mean(0, keepdim=True).expand_as(u0[layer])  # (B, *shape), one state for all
        scores, _ = generation_scores(network, codec, batch, initial=u)
        out[layer] = {k: scores[k] for k in ("vision_mse", "joint_rmse_deg")}
    return out


def swap_recovery(
    network: PVMDNN,
    codec: SoftmaxCodec,
    batch: dict[str, Tensor],
    swap_step: int,
    at: Sequence[int],
) -> dict[str, dict]:
    """Which layers follow whom after one pathway is swapped for another primitive's mid-sequence.

    For each pathway ("V", "P"), closed-loop generation of the training primitives in which that
    pathway takes, after step t_r - 1 (t_r = ``swap_step``), the state and fed-back input of the same
    pathway of primitive b + 1 mod B (:meth:`PVMDNN.rollout_with_reset` with ``source``). For every layer
    and every step t in ``at``: the mean squared distance of its activations v^t to those of plain
    generation of *this* primitive (``own``) and of the swap's source (``source``). A layer that has
    switched back has ``own`` near 0; one that carries on the source's primitive has ``source`` near 0.
    ``joint_rmse_deg`` is the joint error against this primitive at those steps.

    Returns:
        pathway -> {"own": layer -> [distance per step], "source": ..., "joint_rmse_deg": [...], "steps": at,
        "swap_step": t_r}.
    """
    vision, motor, joints = batch["vision"], batch["motor"], batch["joints"]
    steps, batch_size = vision.shape[1] - 1, vision.shape[0]
    if batch_size < 2:
        raise ValueError(f"swap_recovery needs at least 2 sequences to swap between, got {batch_size}")
    if not all(swap_step - 1 <= t < steps for t in at):
        raise ValueError(f"swap_recovery: every step in at={list(at)} must be in [{swap_step - 1}, {steps - 1}]")
    source = swap_partners(batch_size, 1, vision.device)
    out = {}
    with torch.no_grad():
        u0 = network.learned_initial_internal(batch["idxd"])
        plain = network.rollout(u0, steps, "closed", vision, motor, "all")
        for name, layers in (("V", VISUAL_LAYERS), ("P", PROPRIO_LAYERS)):
            keep = _neutral_masks(u0, layers)
            swapped = network.rollout_with_reset(u0, steps, vision, motor, swap_step, keep, "all", source=source)
            own, src = {}, {}
            for k in LAYERS:
                a, p = swapped.activations[k].flatten(2), plain.activations[k].flatten(2)  # (B, T, N)
                own[k] = [float((a[:, t] - p[:, t]).pow(2).mean()) for t in at]
                src[k] = [float((a[:, t] - p[source, t]).pow(2).mean()) for t in at]
            err = (codec.decode(swapped.motor) - joints[:, 1:]).pow(2).mean((0, 2)).sqrt()  # (T,)
            out[name] = {
                "own": own,
                "source": src,
                "joint_rmse_deg": [float(err[t]) for t in at],
                "steps": list(at),
                "swap_step": int(swap_step),
            }
    return out


def recognition_scores(
    result: ERSResult, labels: Tensor, target: RecognitionTarget | None, skip: int
) -> dict[str, float]:
    """``recognition_acc`` and ``gesture_type_acc`` of a result's recorded activations against ``target``.

    Args:
        result: ERS or entrainment result recording the target's layers.
        labels: True primitive label of every step, (B, >= T'); -1 where unknown.
        target: The reference; ``None`` gives no scores.
        skip: Steps left out at the start of every segment (the window W).

    Returns:
        The two scores, or ``{}`` (not NaN) without a reference or where a step has no label (a test
        file without ``labels``): recognition is not scored then.
    """
    labels = labels[:, : result.vision.shape[1]]
    if target is None or not bool((labels >= 0).all()):
        return {}
    pred = nearest_labels(target.reference, result.activations)  # (B, T')
    return {
        "recognition_acc": segment_accuracy(pred, labels, skip=skip),
        "gesture_type_acc": gesture_accuracy(pred, labels, target.gesture_of, skip=skip),
    }


def recognition_nan_reason(labels: Tensor, target: RecognitionTarget | None, skip: int, steps: int) -> str | None:
    """Why :func:`recognition_scores` gives NaN on these test sequences, in one line; ``None`` where it does not.

    Args:
        labels: True primitive label of every step, (B, L) (-1 where unknown).
        target: The recognition reference (``None``: no training sequences to compare with).
        skip: Steps left out at the start of every segment (the window W).
        steps: ERS time steps scored per sequence.
    """
    labels = labels[:, :steps]
    if target is None:
        return "no training sequences to recognise the primitives against"
    if not bool((labels >= 0).all()):
        return "the test sequences carry no per-step primitive labels"
    if not bool(scored_mask(labels, skip).any()):
        return f"segments shorter than the window: every segment of the {steps} scored steps is at most W = {skip} long"
    return None


def training_frame_of(labels: Tensor) -> Tensor:
    """(B, L) labels -> (B, L) training frame that each test frame corresponds to at the training tempo.

    The segment holding the home frame 0 maps test frame t to training frame t; a later segment maps
    its first frame to training frame 1 (training frame 0 is the home posture, which the previous
    segment ends in). Used by :func:`replay_scores` and :func:`state_distances`.
    """
    return segment_offsets(labels) + (segment_index(labels) > 0).long()


def replay_sums(
    train: dict[str, Tensor], test: dict[str, Tensor], steps: int | None = None
) -> dict[str, dict[str, Tensor]]:
    """Two predictors that are *told* the true primitive of every test step: yardsticks, not models.

    * ``replay``: the recorded training sequence of the step's primitive, played from the
      segment's onset at the training tempo. This is what perfect recognition followed by a replay
      of the learned primitive reaches: whatever error is left comes from the test sequences'
      time warp (and noise), which only tracking the observed tempo removes.
    * ``primitive_mean``: that training sequence's mean frame and mean joints, at every step of
      its segment.

    A segment is a run of one label in ``test["labels"]``. The run that starts the sequence (with
    the home frame 0) maps test frame t of it to training frame t; a later run maps its first frame
    to training frame 1 (training frame 0 is the home posture, which the previous segment ends in).
    Frames past the training sequence's end repeat its last frame. Scored like Experiment 2's
    conditions: frames 1..n (n = ``steps``, default L - 1), vision MSE per pixel, joint RMSE in
    degrees against ``test["joints"]``.

    Args:
        train: ``vision`` (N, T+1, H, W) and ``joints`` (N, T+1, D) of the training primitives, in
            the order the labels index.
        test: ``vision`` (B, L, H, W), ``joints`` (B, L, D) and ``labels`` (B, L).
        steps: Score the first ``steps`` predicted frames only, as Experiment 2 with ``steps``.

    Returns:
        ``{"replay": {...}, "primitive_mean": {...}}``, each the per-sequence sums ``vision_se``, ``vision_n``,
        ``joint_se``, ``joint_n`` of :func:`condition_sums` ((B,) float64; :func:`replay_scores` reduces them).

    Raises:
        ValueError: If a label is missing (< 0) or does not index a training sequence.
    """
    labels = test["labels"]
    n_train, length = train["vision"].shape[:2]
    if labels.min() < 0 or labels.max() >= n_train:
        raise ValueError(
            f"replay_scores needs the primitive label of every test step in 0..{n_train - 1}, got labels in "
            f"{int(labels.min())}..{int(labels.max())}"
        )
    L = labels.shape[1]
    frame = training_frame_of(labels).clamp(max=length - 1)  # training frame of every test step, (B, L)
    mean_v, mean_j = train["vision"].mean(1), train["joints"].mean(1)  # (N, H, W), (N, D)
    predictors = {
        "replay": (train["vision"][labels, frame], train["joints"][labels, frame]),
        "primitive_mean": (mean_v[labels], mean_j[labels]),
    }
    n = L - 1 if steps is None else min(int(steps), L - 1)
    out = {}
    for name, (v, j) in predictors.items():  # (B, L, H, W), (B, L, D)
        err_v = (v[:, 1 : n + 1].double() - test["vision"][:, 1 : n + 1].double()).pow(2).flatten(1)  # (B, n·H·W)
        err_j = (j[:, 1 : n + 1].double() - test["joints"][:, 1 : n + 1].double()).pow(2).flatten(1)  # (B, n·D)
        out[name] = {
            "vision_se": err_v.sum(1),
            "vision_n": err_v.new_full((err_v.shape[0],), float(err_v.shape[1])),
            "joint_se": err_j.sum(1),
            "joint_n": err_j.new_full((err_j.shape[0],), float(err_j.shape[1])),
        }
    return out


def replay_scores(
    train: dict[str, Tensor], test: dict[str, Tensor], steps: int | None = None
) -> dict[str, dict[str, float]]:
    """The yardsticks of :func:`replay_sums` as scores: ``{"replay": {...}, "primitive_mean": {...}}``, each
    with ``vision_mse`` and ``joint_rmse_deg`` pooled over the test sequences (see :func:`replay_sums`)."""
    return {name: scores_from_sums(sums) for name, sums in replay_sums(train, test, steps).items()}


def state_distances(
    generated: dict[str, Tensor], activations: dict[str, Tensor], labels: Tensor, skip: int = 0
) -> dict[str, dict[str, float]]:
    """How near a condition's states come to the network's own trajectory of the primitive it observes.

    Test step t (input frame t) is matched to step φ of the generated trajectories, φ the training
    frame of test frame t (:func:`training_frame_of`). Per layer, with v the activations and
    d(a, b) = sqrt(mean_i (a_i - b_i)^2):

    * ``true``: d(v^t, v_gen[p, φ]), p the step's labelled primitive;
    * ``nearest_other``: min over the other primitives q of d(v^t, v_gen[q, φ]);
    * ``spread``: d(v_gen[p, φ], v_gen[q, φ]) averaged over the pairs p != q: how far apart the
      network's own trajectories of two primitives are at that step;

    each averaged over the scored steps (at least ``skip`` steps into their segment, φ inside the
    generated trajectories). ``true`` well below ``spread`` means the condition runs the layer along
    the network's own trajectory of the observed primitive; ``true`` near ``spread`` means its states
    are no nearer that trajectory than another primitive's, whatever the outputs fit. Matching by φ
    assumes the training tempo: on time-warped test sequences (``time_jitter`` > 0) ``true`` also
    measures the warp.

    Args:
        generated: Layer -> v (N, T, ...) of closed-loop generation of the N training primitives from
            their learned initial states, in the order the labels index (Experiment 1's rollout).
        activations: Layer -> v (B, T', ...) recorded during a condition (``ERSResult.activations``).
        labels: (B, L) primitive label of every test frame, L > T'.
        skip: Leave out the first ``skip`` steps of every segment (e.g. the ERS window).

    Returns:
        Layer (present in both mappings) -> ``{"true", "nearest_other", "spread", "steps"}``.

    Raises:
        ValueError: If a label is missing or does not index a generated trajectory, or if no step is scored.
    """
    layers = [k for k in generated if k in activations]
    if not layers:
        raise ValueError(f"state_distances: no layer in both {sorted(generated)} and {sorted(activations)}")
    n_gen, t_gen = generated[layers[0]].shape[:2]
    if n_gen < 2:
        raise ValueError(f"state_distances needs the trajectories of at least 2 primitives, got {n_gen}")
    if labels.min() < 0 or labels.max() >= n_gen:
        raise ValueError(
            f"state_distances needs the primitive label of every test step in 0..{n_gen - 1}, got labels in "
            f"{int(labels.min())}..{int(labels.max())}"
        )
    steps = activations[layers[0]].shape[1]
    phase = training_frame_of(labels)[:, :steps]  # (B, T')
    scored = (phase < t_gen) & (segment_offsets(labels)[:, :steps] >= skip)  # (B, T')
    if not bool(scored.any()):
        raise ValueError(f"state_distances: no step is scored (skip={skip}, {steps} steps)")
    phi, true = phase[scored], labels[:, :steps][scored]  # (M,)
    out = {}
    for k in layers:
        if generated[k].shape[2:] != activations[k].shape[2:]:
            raise ValueError(
                f"state_distances: layer {k} is {tuple(generated[k].shape[2:])} in the generated trajectories "
                f"but {tuple(activations[k].shape[2:])} in the condition's activations"
            )
        gen = generated[k].detach().flatten(2).double()  # (N, T, D)
        act = activations[k].detach().flatten(2).double()[scored]  # (M, D)
        dist = (gen[:, phi] - act).pow(2).mean(-1).sqrt()  # (N, M)
        m = torch.arange(dist.shape[1], device=dist.device)
        others = ~torch.eye(n_gen, dtype=torch.bool, device=gen.device)
        d_true = dist[true, m]
        dist[true, m] = math.inf
        pair = torch.cdist(gen.transpose(0, 1), gen.transpose(0, 1)) / math.sqrt(gen.shape[2])  # (T, N, N)
        spread = pair[:, others].mean(-1)  # (T,)
        out[k] = {
            "true": float(d_true.mean()),
            "nearest_other": float(dist.min(0).values.mean()),
            "spread": float(spread[phi].mean()),
            "steps": int(scored.sum()),
        }
    return out


def scores_by_segment(result: ERSResult, batch: dict[str, Tensor], codec: SoftmaxCodec) -> dict[str, list[float]]:
    """Vision MSE and joint RMSE of a condition on each segment of the test sequences separately.

    Segment k is the k-th primitive of every test sequence (runs of one label in
    ``batch["labels"]``), pooled over the sequences; a predicted frame t+1 belongs to the segment
    of frame t+1. Shows how the predictions hold up over a long test sequence: the first segment
    starts from the home posture, as every training primitive does; the later ones start from
    the previous primitive's end, mid-run.

    Returns:
        ``{"vision_mse": [...], "joint_rmse_deg": [...]}``, one value per segment (NaN where a
        segment has no scored step, e.g. with ``steps`` shorter than the sequences).
    """
    steps = result.vision.shape[1]
    n = min(steps, batch["vision"].shape[1] - 1)
    index = segment_index(batch["labels"])  # (B, L)
    seg = index[:, 1 : n + 1]  # (B, n)
    err_v = (result.vision[:, :n] - batch["vision"][:, 1 : n + 1]).pow(2).flatten(2).mean(-1)  # (B, n)
    err_j = (codec.decode(result.motor[:, :n].detach()) - batch["joints"][:, 1 : n + 1]).pow(2).mean(-1)
    out: dict[str, list[float]] = {"vision_mse": [], "joint_rmse_deg": []}
    for k in range(int(index.max()) + 1):
        m = seg == k
        if not m.any():
            out["vision_mse"].append(math.nan)
            out["joint_rmse_deg"].append(math.nan)
            continue
        out["vision_mse"].append(float(err_v[m].mean()))
        out["joint_rmse_deg"].append(float(err_j[m].mean().sqrt()))
    return out


def segment_start_scores(
    network: PVMDNN,
    codec: SoftmaxCodec,
    batch: dict[str, Tensor],
    config: ERSConfig,
    conditions: Sequence[str] = tuple(CONDITIONS),
    progress=None,
    subspace: StateSubspace | None = None,
) -> list[dict[str, dict[str, float]]]:
    """Each later primitive of the test sequences scored as if the sequence started there, from neutral states.

    For segment k >= 1 (the (k+1)-th primitive, a run of one label in ``batch["labels"]``) every test
    sequence is cut to begin at the frame before the segment's first one: the home frame that ends the
    previous primitive, where every training primitive starts. Each condition then runs from neutral
    states over that segment only (its shortest length across the sequences), as on a fresh test
    sequence. Set beside :func:`scores_by_segment` of the whole run, this separates what a condition
    loses by running on from earlier primitives (states carried past the training length, a switch
    of primitive) from what it loses on the primitive itself.

    Args:
        network, codec, config, conditions, progress, subspace: As in :func:`experiment2_scores`.
        batch: ``vision``, ``motor``, ``joints`` and ``labels`` (B, L, ...) of the test sequences.

    Returns:
        One entry per segment k = 1..K-1: condition -> ``{"vision_mse", "joint_rmse_deg"}``.
    """
    index = segment_index(batch["labels"])  # (B, L)
    length = index.shape[1]
    out = []
    for k in range(1, int(index.max()) + 1):
        here = index == k  # (B, L)
        if not bool(here.any(1).all()):
            raise ValueError(f"segment_start_scores: not every test sequence has a segment {k + 1}")
        starts = [int(here[b].nonzero()[0]) - 1 for b in range(index.shape[0])]
        n = int(here.sum(1).min())
        cut = {
            key: torch.stack([x[b, s : s + n + 1] for b, s in enumerate(starts)])
            for key, x in batch.items()
            if x.dim() >= 2 and x.shape[1] == length
        }  # (B, n + 1, ...)
        scores, _ = experiment2_scores(network, codec, cut, config, None, conditions, n, progress, subspace=subspace)
        out.append({c: {m: v[m] for m in ("vision_mse", "joint_rmse_deg")} for c, v in scores.items()})
    return out


def condition_sums(
    result: ERSResult, batch: dict[str, Tensor], codec: SoftmaxCodec, target: RecognitionTarget | None, skip: int
) -> dict[str, Tensor]:
    """Per-sequence sums that a condition's scores are ratios of, so that scores pool over batches and processes.

    Each metric of :func:`experiment2_scores` pools over every scored frame of every sequence, so the
    scores of a set of sequences follow from these sums added over its sequences
    (:func:`scores_from_sums`), whatever batches or processes the sequences were split into.

    Args:
        result: ERS or entrainment result of the batch (recording ``target``'s layers).
        batch: ``vision`` (B, L, H, W), ``joints`` (B, L, D), ``labels`` (B, L).
        codec: Decodes predicted softmax codes to degrees.
        target: Recognition reference; ``None`` leaves recognition unscored (no recognition keys).
        skip: Steps left out at the start of every segment in recognition (the window W).

    Returns:
        key -> (B,) float64: ``vision_se`` (Σ over the scored frames and pixels of (v̄ - v)^2) and
        ``vision_n`` (their number), ``joint_se`` (Σ over frames and joints of the squared angle error,
        deg^2) and ``joint_n``, ``recognition_hits`` / ``recognition_n`` and ``gesture_hits`` /
        ``gesture_n`` (correctly labelled and scored steps; 0 for a sequence with an unlabelled step, none
        without ``target``) and ``labelled_sequences`` (1 where every step is labelled); for ERS also
        ``ers_iterations_sum`` / ``ers_iterations_n`` (Adam updates
        over the time steps t >= 1, and their number).
    """
    steps = result.vision.shape[1]
    length = batch["vision"].shape[1]
    n = min(steps, length - 1)  # entry t predicts frame t+1
    b = result.vision.shape[0]
    err_v = (result.vision[:, :n].detach().double() - batch["vision"][:, 1 : n + 1].double()).pow(2)  # (B, n, H, W)
    angles = codec.decode(result.motor[:, :n].detach()).double()  # (B, n, D)
    err_j = (angles - batch["joints"][:, 1 : n + 1].double()).pow(2)
    sums = {
        "vision_se": err_v.flatten(1).sum(1),
        "vision_n": err_v.new_full((b,), float(err_v[0].numel())),
        "joint_se": err_j.flatten(1).sum(1),
        "joint_n": err_j.new_full((b,), float(err_j[0].numel())),
    }
    if result.iterations is not None and steps > 1:  # ERS: t = 0 has an empty window and no updates
        updates = result.iterations[:, 1:].double()  # (B, T' - 1)
        sums["ers_iterations_sum"] = updates.sum(1)
        sums["ers_iterations_n"] = updates.new_full((b,), float(updates.shape[1]))
    labels = batch["labels"][:, :steps]  # (B, T')
    if target is None:
        return sums  # no reference: recognition is not scored
    pred = nearest_labels(target.reference, result.activations)  # (B, T')
    scored = scored_mask(labels, skip).view(labels.shape)  # (B, T')
    lookup = torch.as_tensor(target.gesture_of, dtype=torch.long, device=labels.device)
    labelled = (labels >= 0).all(1)  # (B,)
    same_gesture = lookup[pred] == lookup[labels.clamp_min(0)]
    count = scored.sum(1).double()
    sums["labelled_sequences"] = labelled.double()  # recognition is scored where at least one is labelled
    for name, hits in (("recognition", (pred == labels) & scored), ("gesture", same_gesture & scored)):
        # a sequence with an unlabelled step adds nothing: recognition pools over the labelled ones
        sums[f"{name}_hits"] = torch.where(labelled, hits.sum(1).double(), 0.0)
        sums[f"{name}_n"] = torch.where(labelled, count, 0.0)
    return sums


def scores_from_sums(sums: dict[str, Tensor | float]) -> dict[str, float]:
    """Scores from the sums of :func:`condition_sums` (or :func:`replay_sums`), each already added over sequences.

    ``vision_mse`` = Σ vision_se / Σ vision_n, ``joint_rmse_deg`` = sqrt(Σ joint_se / Σ joint_n),
    ``recognition_acc`` = Σ recognition_hits / Σ recognition_n, ``gesture_type_acc`` likewise,
    ``ers_iterations`` = Σ ers_iterations_sum / Σ ers_iterations_n; NaN where nothing is scored. Only the
    metrics whose sums are given are returned.
    """
    total = {k: float(v.sum()) if isinstance(v, Tensor) else float(v) for k, v in sums.items()}

    def ratio(num: str, den: str) -> float:
        return total[num] / total[den] if total[den] > 0 else math.nan  # NaN sums stay NaN

    out = {}
    if "vision_se" in total:
        out["vision_mse"] = ratio("vision_se", "vision_n")
    if "joint_se" in total:
        out["joint_rmse_deg"] = math.sqrt(ratio("joint_se", "joint_n"))
    if total.get("labelled_sequences", 1.0) > 0:  # no labelled sequence: recognition is not scored at all
        if "recognition_hits" in total:  # NaN where labelled steps exist but none could be scored
            out["recognition_acc"] = ratio("recognition_hits", "recognition_n")
        if "gesture_hits" in total:
            out["gesture_type_acc"] = ratio("gesture_hits", "gesture_n")
    if "ers_iterations_sum" in total:
        out["ers_iterations"] = ratio("ers_iterations_sum", "ers_iterations_n")
    return out


def experiment2_sums(
    network: PVMDNN,
    codec: SoftmaxCodec,
    batch: dict[str, Tensor],
    config: ERSConfig,
    target: RecognitionTarget | dict[str, RecognitionTarget] | None,
    conditions: Sequence[str] = tuple(CONDITIONS),
    steps: int | None = None,
    progress=None,
    record: Sequence[str] = (),
    subspace: StateSubspace | None = None,
) -> tuple[dict[str, dict[str, Tensor]], dict[str, ERSResult]]:
    """Experiment 2 on test sequences, as per-sequence sums (:func:`condition_sums`) instead of scores.

    What :func:`experiment2_scores` reduces; ``trainer.test`` adds the sums over batches and processes.

    Args:
        network: The trained network (weights are left untouched).
        codec: Decodes predicted softmax codes to degrees.
        batch: ``vision`` (B, L, H, W), ``motor`` (B, L, D, S), ``joints`` (B, L, D), ``labels`` (B, L).
        config: ERS settings (W, iterations, lr, ...).
        target: Recognition reference, or one per condition (:func:`recognition_targets`); ``None``
            skips recognition (no recognition sums).
        conditions: A subset of :data:`CONDITIONS`.
        steps: ERS time steps per sequence (default: all but the last frame).
        progress: Passed to :meth:`ErrorRegression.run`.
        record: Layers to record besides the recognition layers (e.g. ``("PF",)`` for Fig. 4).
        subspace: The training primitives' state subspace, needed when ``config.subspace`` is set
            (:func:`ers_subspace`).

    Returns:
        (condition -> sum -> (B,) tensor, condition -> :class:`ERSResult`).
    """
    unknown = [c for c in conditions if c not in CONDITIONS]
    if unknown:
        raise ValueError(f"unknown ERS test conditions {unknown}; expected some of {tuple(CONDITIONS)}")
    vision, motor = batch["vision"], batch["motor"]
    length = vision.shape[1]
    steps = length - 1 if steps is None else min(int(steps), length - 1)
    targets = target if isinstance(target, dict) else {c: target for c in conditions}
    needed = {k for c in conditions if targets.get(c) is not None for k in targets[c].reference.layers}
    base = tuple(k for k in LAYERS if k in needed) or SLOW_LAYERS
    record = base + tuple(k for k in record if k not in base)
    results: dict[str, ERSResult] = {}
    ers_conditions = [c for c in conditions if CONDITIONS[c][0] == "ers"]
    if ers_conditions:  # all ERS conditions in one batch, one forward over all of them
        b = vision.shape[0]
        modality = [CONDITIONS[c][1] for c in ers_conditions for _ in range(b)]
        k = len(ers_conditions)
        res = ErrorRegression(network, config, subspace).run(
            vision.repeat(k, 1, 1, 1),
            motor.repeat(k, 1, 1, 1),
            steps=steps,
            modality=modality,
            record=record,
            progress=progress,
        )
        for i, c in enumerate(ers_conditions):
            results[c] = res.select(slice(i * b, (i + 1) * b))
    for c in conditions:
        if CONDITIONS[c][0] == "entrain":
            results[c] = entrain(network, vision, motor, CONDITIONS[c][1], record=record, steps=steps)
    sums = {c: condition_sums(results[c], batch, codec, targets.get(c), config.window) for c in conditions}
    return sums, results


def experiment2_scores(
    network: PVMDNN,
    codec: SoftmaxCodec,
    batch: dict[str, Tensor],
    config: ERSConfig,
    target: RecognitionTarget | dict[str, RecognitionTarget] | None,
    conditions: Sequence[str] = tuple(CONDITIONS),
    steps: int | None = None,
    progress=None,
    record: Sequence[str] = (),
    subspace: StateSubspace | None = None,
) -> tuple[dict[str, dict[str, float]], dict[str, ERSResult]]:
    """Experiment 2 on test sequences: ERS (both conditions in one batch) and entrainment.

    Args:
        network: The trained network (weights are left untouched).
        codec: Decodes predicted softmax codes to degrees.
        batch: ``vision`` (B, L, H, W), ``motor`` (B, L, D, S), ``joints`` (B, L, D), ``labels`` (B, L).
        config: ERS settings (W, iterations, lr, ...).
        target: Recognition reference, or one per condition (:func:`recognition_targets`); ``None``
            skips recognition (no ``recognition_acc`` / ``gesture_type_acc`` keys, as for unlabelled
            test sequences).
        conditions: A subset of :data:`CONDITIONS`.
        steps: ERS time steps per sequence (default: all but the last frame).
        progress: Passed to :meth:`ErrorRegression.run`.
        record: Layers to record besides the recognition layers (e.g. ``("PF",)`` for Fig. 4).
        subspace: The training primitives' state subspace, needed when ``config.subspace`` is set
            (:func:`ers_subspace`).

    Returns:
        (condition -> metric -> value, condition -> :class:`ERSResult`); the metrics pool over every
        scored frame (step) of the batch's sequences (:func:`scores_from_sums`). They are :data:`METRICS`,
        and for the ERS conditions also :data:`ERS_METRICS` (``ers_iterations``: the mean Adam updates
        per time step, ``config.iterations`` unless ``config.stop_error`` / ``stop_improvement`` /
        ``budget_ms`` stop them earlier).
    """
    sums, results = experiment2_sums(
        network, codec, batch, config, target, conditions, steps, progress, record, subspace
    )
    return {c: scores_from_sums(s) for c, s in sums.items()}, results

"""The learned repertoire ERS can draw on, beyond the paper: subspaces, intention mixtures, proposals.

Every option here is off by default (the paper's plain ERS uses none of it) and is set in
``ERSConfig.extensions`` (see :class:`~pvmdnn.ers.config.ERSConfig`):

* ``subspace``: a layer's window start U_s moves only along the leading principal directions of its
  states in the training primitives' closed-loop runs (:class:`StateSubspace`), Adam updating the
  coordinates z along them instead of the units (:class:`SubspaceCoordinates`,
  :func:`subspace_coordinates`, :func:`start_states`); ``subspace_prior`` adds a penalty pulling U_s
  towards the nearest of those training states (:func:`nearest_state_penalty`).
* ``start_intentions``: the windows at the sequence start begin from a softmax-weighted mean of the
  learned intentions U_0^(i) (:class:`IntentionMixture`, :func:`intention_mixture`).
* ``proposals``: before its Adam updates a sliding window (s > 0) may jump to a state along the
  training primitives' closed-loop runs where that state explains the window's observations better
  than the warm start (:func:`propose`).

The engine (:mod:`pvmdnn.ers.engine`) calls these; this module does not import it (the rollout of a
candidate window is passed in as a function).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import torch
from torch import Tensor

from pvmdnn.ers.config import PREFIX, ERSConfig, check_inputs, condition_names
from pvmdnn.network import LAYERS, PVMDNN, Rollout

WindowError = Callable[[dict[str, Tensor], Tensor, Tensor, Tensor, Tensor, Tensor], Tensor]


@dataclass
class StateSubspace:
    """Principal directions of layers' internal states u, for ``extensions.subspace``.

    Attributes:
        directions: layer -> (D, K) with D the layer's units (C·H·W for a map): column j is
            σ_j e_j, the j-th principal direction e_j (unit norm) of the centred states times
            their standard deviation σ_j along it, in decreasing σ_j (zero columns where the
            states span fewer than K directions).
        states: layer -> (M, D), the states the directions were taken from (for
            ``extensions.subspace_prior``); ``None`` when not kept.
        runs: The closed-loop runs themselves, every layer's u recorded (``internal``; no ``activations``),
            (N, T, ...) (for ``extensions.proposals``); ``None`` when not kept.
    """

    directions: dict[str, Tensor]
    states: dict[str, Tensor] | None = None
    runs: Rollout | None = None

    @classmethod
    def from_states(cls, internal: dict[str, Tensor], components: dict[str, int]) -> StateSubspace:
        """PCA of recorded internal states.

        Args:
            internal: layer -> u over time, (N, T, *layer_shape) (e.g. ``Rollout.internal``).
            components: layer -> K, the number of directions to keep.
        """
        out, states = {}, {}
        for k, n in components.items():
            if k not in internal:
                raise ValueError(f"no internal states of layer {k} to take its subspace from; got {sorted(internal)}")
            x = internal[k].detach().flatten(2).flatten(0, 1)  # (N T, D)
            states[k] = x
            if n > x.shape[1]:
                raise ValueError(
                    f"{PREFIX}.extensions subspace: layer {k} has {x.shape[1]} units, "
                    f"fewer than the {n} components asked"
                )
            x = x - x.mean(0)
            _, sv, vh = torch.linalg.svd(x, full_matrices=False)  # vh: (r, D), r = min(N T, D)
            std = sv / math.sqrt(x.shape[0])
            d = x.new_zeros(x.shape[1], n)
            r = min(n, vh.shape[0])
            d[:, :r] = vh[:r].t() * std[:r]
            out[k] = d
        return cls(out, states)

    @classmethod
    def from_network(
        cls,
        network: PVMDNN,
        vision: Tensor,
        motor: Tensor,
        components: dict[str, int],
        index: Tensor | None = None,
        keep_runs: bool = False,
    ) -> StateSubspace:
        """PCA of the closed-loop trajectories of the training primitives (Experiment 1's generation).

        Every sequence is generated from its learned initial state with its first frame as input
        and the network's own predictions afterwards, for as many steps as it has frames.

        Args:
            network: The trained network.
            vision: Training frames, (N, T, H, W) (only frame 0 and T are read).
            motor: Training softmax codes, (N, T, D, S) (only frame 0 is read).
            components: layer -> K (e.g. ``ERSConfig.subspace_components``).
            index: The learned initial state of each sequence, (N,); default 0..N-1.
            keep_runs: Keep the runs, with every layer's u recorded, as ``runs`` (for ``extensions.proposals``;
                the activations v are dropped: proposals read only u and the predictions).
        """
        check_inputs(network, vision, motor)
        if index is None:
            index = torch.arange(vision.shape[0], device=vision.device)
        with torch.no_grad():
            u0 = network.learned_initial_internal(index)
            record = LAYERS if keep_runs else tuple(components)
            r = network.imagine(u0, vision[:, 0], motor[:, 0], vision.shape[1], record=record)
        out = cls.from_states(r.internal, components)
        if keep_runs:
            out.runs = replace(r, activations={})
        return out


@dataclass
class SubspaceCoordinates:
    """The coordinates ERS optimises for one layer moved within its subspace (``extensions.subspace``).

    Attributes:
        z: Leaf coordinates, (B, K), zero at every window start.
        inside: Whether element b moves this layer within the subspace, (B, 1, ...) bool.
        columns: 0/1 per element and coordinate, (B, K): the first K_b of them are used.
        directions: scale · σ_j e_j as columns, (D, K).
        states: The layer's training states M_j for ``extensions.subspace_prior``, (M, D); ``None`` without it.
        variance: Their total variance Σ_d Var(M)_d, a 0-d tensor; ``None`` without it.
    """

    z: Tensor
    inside: Tensor
    columns: Tensor
    directions: Tensor
    states: Tensor | None = None
    variance: Tensor | None = None


@dataclass
class IntentionMixture:
    """What ERS optimises to start from the learned intentions (``extensions.start_intentions``).

    Attributes:
        logits: Leaf logits α of the weights π = softmax(α), (B, N); zero (equal weights) at first.
        inside: Whether element b uses them, (B, 1) bool.
        intentions: layer -> the N learned initial states U_0^(i), flattened, (N, D).
    """

    logits: Tensor
    inside: Tensor
    intentions: dict[str, Tensor]

    def add_to(self, u: dict[str, Tensor]) -> dict[str, Tensor]:
        """U_0 + Σ_i π_i U_0^(i) for the elements that use the weights; the others unchanged."""
        pi = torch.where(self.inside, torch.softmax(self.logits, -1), 0.0)  # (B, N)
        return {k: x + (pi @ self.intentions[k]).view_as(x) for k, x in u.items()}


def subspace_coordinates(
    config: ERSConfig, subspace: StateSubspace | None, w: Tensor, params: dict[str, Tensor]
) -> dict[str, SubspaceCoordinates]:
    """layer -> the coordinates z of the layers some element moves within its subspace (``extensions.subspace``).

    Args:
        config: The ERS settings.
        subspace: The principal directions (and, for ``subspace_prior``, the training states).
        w: (w_V, w_P) per element, (B, 2): each element's condition.
        params: The leaves U_s, layer -> (B, *shape).
    """
    cfg = config
    names = condition_names(w)
    out = {}
    for k, n_max in cfg.subspace_components.items():
        counts = [cfg.subspace_for(m).get(k, 0) for m in names]
        if not any(counts):
            continue
        x = params[k]
        columns = x.new_tensor([[float(j < c) for j in range(n_max)] for c in counts])  # (B, K)
        inside = x.new_tensor([c > 0 for c in counts], dtype=torch.bool).view(-1, *([1] * (x.dim() - 1)))
        directions = subspace.directions[k][:, :n_max].to(x) * cfg.subspace_scale  # (D, K)
        z = x.new_zeros(x.shape[0], n_max).requires_grad_(True)
        states = subspace.states[k].to(x) if cfg.subspace_prior > 0 else None
        variance = None if states is None else states.var(0).sum()
        out[k] = SubspaceCoordinates(z, inside, columns, directions, states, variance)
    return out


def intention_mixture(
    config: ERSConfig, network: PVMDNN, w: Tensor, params: dict[str, Tensor]
) -> IntentionMixture | None:
    """The weights over the learned intentions if some element's condition starts from them, else ``None``.

    Args:
        config: The ERS settings (``start_intentions``).
        network: The trained network, whose learned initial states U_0^(i) are the intentions.
        w: (w_V, w_P) per element, (B, 2).
        params: The leaves U_0^free, layer -> (B, *shape).
    """
    flags = [config.start_intentions_for(m) for m in condition_names(w)]
    if not any(flags):
        return None
    net = network
    ref = next(iter(params.values()))
    learned = net.learned_initial_internal(torch.arange(net.num_sequences, device=ref.device))
    intentions = {k: learned[k].detach().to(ref).flatten(1) for k in params}  # (N, D)
    logits = ref.new_zeros(ref.shape[0], net.num_sequences).requires_grad_(True)  # (B, N)
    inside = torch.tensor(flags, device=ref.device).view(-1, 1)
    return IntentionMixture(logits, inside, intentions)


def start_states(
    params: dict[str, Tensor],
    base: dict[str, Tensor],
    coords: dict[str, SubspaceCoordinates],
    mixture: IntentionMixture | None = None,
) -> dict[str, Tensor]:
    """U_s: the leaf states, U_s^warm + z Dᵀ for the elements that move a layer within its subspace,
    plus Σ_i π_i U_0^(i) where a window at the sequence start draws on the learned intentions."""
    u = dict(params)
    for k, c in coords.items():
        u[k] = torch.where(c.inside, base[k] + (c.z @ c.directions.t()).view_as(base[k]), params[k])
    return u if mixture is None else mixture.add_to(u)


def nearest_state_penalty(u: dict[str, Tensor], coords: dict[str, SubspaceCoordinates]) -> Tensor:
    """Σ_layers min_j ||U_s - M_j||² / Σ_d Var(M)_d per element, (B,) (``extensions.subspace_prior``).

    Zero for the elements that do not move a layer within its subspace.
    """
    total = None
    for k, c in coords.items():
        x = u[k].flatten(1)  # (B, D)
        m = c.states  # (M, D)
        d2 = (x.pow(2).sum(1, keepdim=True) - 2.0 * x @ m.t() + m.pow(2).sum(1)).amin(1)  # (B,)
        d2 = torch.where(c.inside.flatten(), d2.clamp_min(0.0), 0.0) / c.variance
        total = d2 if total is None else total + d2
    return total


def propose(
    runs: Rollout,
    candidates: int,
    window_error: WindowError,
    params: dict[str, Tensor],
    first_v: Tensor,
    first_m: Tensor,
    target_v: Tensor,
    target_m: Tensor,
    w: Tensor,
    enabled: Tensor,
    observed: Tensor,
    restart: dict[str, Tensor],
) -> tuple[Tensor, Tensor, Tensor]:
    """Jump U_s to a state of the learned repertoire where that lowers the window error (``extensions.proposals``).

    The repertoire is ``runs`` (``StateSubspace.runs``): the training primitives' closed-loop runs, u_{i,j} the state
    after step j of primitive i's run, which predicted frame j+1. A window of n steps from
    U_s = u_{i,p-1} (input p) predicts frames p+1..p+n, which the run predicted at its steps p..p+n-1.

    Args:
        runs: The training primitives' closed-loop runs, every layer's u recorded, (N, T, ...).
        candidates: How many screened candidates to roll out (``extensions.proposal_candidates``).
        window_error: ``window_error(u, vision_in, motor_in, target_v, target_m, w)``: the window error E of a
            window started from U_s = u (layer -> (E', *shape)) with first inputs (E', 1, H, W), (E', 1, D, S),
            against targets (E', n, ...), per element (E',): the engine's rollout through the window.
        params: The warm-started leaves U_s, layer -> (B, *shape); overwritten in place where the window jumps.
        first_v: The window's first visual input, (B, H, W).
        first_m: Its first proprioceptive input, (B, D, S).
        target_v: Cleaned visual targets of frames s+1..t, (B, n, H, W).
        target_m: Cleaned proprioceptive targets, (B, n, D, S).
        w: (w_V, w_P) per element, (B, 2).
        enabled: Whether element b's condition uses proposals, (B,) bool.
        observed: Whether each modality is observed, (B, 2, 1, 1) bool: its first input stays as it is
            (``ERSConfig.unobserved_first_input="observation"`` keeps both).
        restart: ``restart_masks``: layers that restart from u = 0 where a condition does not optimise them.

    Returns:
        The first inputs (new tensors where the window jumped: the unobserved modality's becomes the
        run's own prediction of frame p) and where the window jumped, (B,) bool.
    """
    n = target_v.shape[1]
    num, length = runs.vision.shape[:2]
    phases = length - n  # p = 1..length-n: the run has predictions of frames p+1..p+n
    jumped = torch.zeros_like(enabled)
    if phases < 1 or not bool(enabled.any()):
        return first_v, first_m, jumped
    idx = enabled.nonzero().flatten()  # (E,)
    we = w[idx]  # (E, 2)
    # Screening: E of the runs' own predictions against the window's observations, for every (i, p).
    score = we.new_zeros(len(idx), num, phases)  # (E, N, P)
    if bool((we[:, 1] > 0).any()):
        tm = target_m[idx].flatten(2)  # (E, n, D S)
        win = runs.motor_log.flatten(2).unfold(1, n, 1)[:, 1 : phases + 1]  # (N, P, D S, n)
        entropy = (tm * tm.clamp_min(1e-12).log()).sum((1, 2))  # Σ P̄ log P̄, (E,)
        kl = entropy[:, None, None] - torch.einsum("end,ipdn->eip", tm, win)  # Σ P̄ log(P̄ / P)
        score = score + we[:, 1, None, None] * kl
    if bool((we[:, 0] > 0).any()):
        tv = target_v[idx].flatten(2)  # (E, n, H W)
        win = runs.vision.flatten(2).unfold(1, n, 1)[:, 1 : phases + 1]  # (N, P, H W, n)
        frame_sq = runs.vision.flatten(2).pow(2).sum(2)  # (N, T): each predicted frame's squared norm
        win_sq = frame_sq.unfold(1, n, 1)[:, 1 : phases + 1].sum(2)  # (N, P): summed over each window
        sq = tv.pow(2).sum((1, 2))[:, None, None] - 2 * torch.einsum("end,ipdn->eip", tv, win)
        score = score + we[:, 0, None, None] * (sq + win_sq)
    k = min(candidates, num * phases)
    top = score.flatten(1).topk(k, largest=False).indices  # (E, k)
    prim, phase = top // phases, top % phases + 1  # primitive i and phase p: U_s = u_{i,p-1}
    count = len(idx)
    obs_v, obs_m = observed[idx, 0].unsqueeze(1), observed[idx, 1].unsqueeze(1)  # (E, 1, 1, 1)
    rep_v = torch.where(obs_v, first_v[idx].unsqueeze(1), runs.vision[prim, phase - 1])  # (E, k, H, W)
    rep_m = torch.where(obs_m, first_m[idx].unsqueeze(1), runs.motor[prim, phase - 1])  # (E, k, D, S)
    cand = {}
    for key, x in params.items():
        rep = runs.internal[key][prim, phase - 1]  # (E, k, *shape)
        if key in restart:
            rep = rep * restart[key][idx].unsqueeze(1)
        cand[key] = torch.cat([x.detach()[idx].unsqueeze(1), rep], 1)  # (E, k+1, *shape): 0 = warm start
    v_in = torch.cat([first_v[idx].unsqueeze(1), rep_v], 1)  # (E, k+1, H, W)
    m_in = torch.cat([first_m[idx].unsqueeze(1), rep_m], 1)

    def flat(x: Tensor) -> Tensor:  # (E, k+1, ...) -> (E (k+1), ...)
        return x.flatten(0, 1)

    def each(x: Tensor) -> Tensor:  # (E, ...) -> (E (k+1), ...)
        return flat(x.unsqueeze(1).expand(count, k + 1, *x.shape[1:]))

    with torch.no_grad():
        u = {key: flat(x) for key, x in cand.items()}
        e = window_error(
            u, flat(v_in).unsqueeze(1), flat(m_in).unsqueeze(1), each(target_v[idx]), each(target_m[idx]), each(we)
        )
        e = e.view(count, k + 1)
        best = e.argmin(1)  # (E,): 0 keeps the warm start
        move = best > 0
        if not bool(move.any()):
            return first_v, first_m, jumped
        rows, pick = idx[move], best[move]
        for key, x in params.items():
            x[rows] = cand[key][move, pick]
        first_v, first_m = first_v.clone(), first_m.clone()
        first_v[rows], first_m[rows] = v_in[move, pick], m_in[move, pick]
    jumped[rows] = True
    return first_v, first_m, jumped

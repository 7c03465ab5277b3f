"""pvmdnn.evaluation: coupling scores (one pathway's intention taken away) and per-condition recognition."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch
from conftest import TINY_IMAGE, smooth_sequences, tiny_network

from pvmdnn.codec import SoftmaxCodec
from pvmdnn.ers import ERSConfig, entrain
from pvmdnn.evaluation import (
    CONDITIONS,
    coupling_scores,
    experiment2_scores,
    generation_scores,
    intention_ablation,
    recognition_targets,
    replay_scores,
    scores_by_segment,
    segment_start_scores,
    slow_layer_stats,
    state_distances,
    swap_recovery,
    training_frame_of,
)
from pvmdnn.network import LAYERS, PROPRIO_LAYERS, VISUAL_LAYERS
from pvmdnn.recognition import segment_index


def batch_of(n: int = 3, length: int = 8) -> dict[str, torch.Tensor]:
    vision, motor, joints = smooth_sequences(n, length, TINY_IMAGE)
    return {
        "vision": torch.from_numpy(vision).double(),
        "motor": torch.from_numpy(motor).double(),
        "joints": torch.from_numpy(joints).double(),
        "idxd": torch.arange(n),
    }


def test_a_neutral_pathway_only_hears_the_other_through_the_lateral_kernels():
    net, codec, batch = tiny_network().double(), SoftmaxCodec(), batch_of()
    base = coupling_scores(net, codec, batch)
    gen, _ = generation_scores(net, codec, batch)
    assert base["vision_mse_visual_neutral"] != gen["vision_mse"]  # the visual intention was removed
    assert base["joint_rmse_deg_proprio_neutral"] != gen["joint_rmse_deg"]
    with torch.no_grad():  # other proprioceptive intentions: the neutral visual pathway hears them via P_S -> V_S
        for k in ("PF", "PM", "PS"):
            net.initial_states[k].mul_(-1.5)
    moved = coupling_scores(net, codec, batch)
    assert moved["vision_mse_visual_neutral"] != base["vision_mse_visual_neutral"]
    with torch.no_grad():  # ...and not at all once the P_S -> V_S kernel is zero
        net.k_p2v.zero_()
        cut = coupling_scores(net, codec, batch)["vision_mse_visual_neutral"]
        for k in ("PF", "PM", "PS"):
            net.initial_states[k].mul_(-1.0)
        assert coupling_scores(net, codec, batch)["vision_mse_visual_neutral"] == cut


def test_intention_ablation_takes_away_only_the_named_layers_intentions():
    net, codec, batch = tiny_network().double(), SoftmaxCodec(), batch_of()
    with torch.no_grad():  # P_S's intentions all alike: averaging them changes nothing
        net.initial_states["PS"][:3] = net.initial_states["PS"][0].clone()
    gen, _ = generation_scores(net, codec, batch)
    ablated = intention_ablation(net, codec, batch, ["VS", "PS"])
    assert set(ablated) == {"VS", "PS"}
    assert ablated["PS"]["vision_mse"] == pytest.approx(gen["vision_mse"], rel=1e-9)
    assert ablated["PS"]["joint_rmse_deg"] == pytest.approx(gen["joint_rmse_deg"], rel=1e-9)
    assert ablated["VS"]["vision_mse"] != pytest.approx(gen["vision_mse"], rel=1e-6)  # V_S's differ
    before = {k: p.detach().clone() for k, p in net.initial_states.items()}
    intention_ablation(net, codec, batch)  # every layer by default, parameters untouched
    assert all(torch.equal(before[k], p) for k, p in net.initial_states.items())


def test_a_pathway_reset_mid_sequence_is_scored_from_the_reset_on():
    net, codec, batch = tiny_network().double(), SoftmaxCodec(), batch_of(length=9)
    scores = coupling_scores(net, codec, batch, reset_step=3)
    assert scores["reset_step"] == 3
    gen, _ = generation_scores(net, codec, batch)
    assert scores["vision_mse_from_reset"] != gen["vision_mse"]  # scored on steps 3.. only
    assert scores["vision_mse_visual_reset"] != scores["vision_mse_from_reset"]
    assert scores["joint_rmse_deg_proprio_reset"] != scores["joint_rmse_deg_from_reset"]
    with torch.no_grad():  # a reset layer is neutral: its old state no longer matters once V_S is cut off
        net.k_p2v.zero_()
        net.k_v2p.zero_()
        cut = coupling_scores(net, codec, batch, reset_step=3)
        for k in ("VF", "VM", "VS"):
            net.initial_states[k].mul_(-1.0)
        moved = coupling_scores(net, codec, batch, reset_step=3)
    assert moved["joint_rmse_deg_proprio_reset"] == cut["joint_rmse_deg_proprio_reset"]  # P never hears V
    assert moved["vision_mse_from_reset"] != cut["vision_mse_from_reset"]


def test_a_swapped_pathway_that_cannot_hear_the_other_carries_on_the_source_primitive():
    net, codec, batch = tiny_network().double(), SoftmaxCodec(), batch_of(n=3, length=9)
    with torch.no_grad():
        net.k_v2p.zero_()  # P_S no longer hears V_S: a swapped P pathway keeps generating its source's joints
        scores = coupling_scores(net, codec, batch, reset_step=3)
        plain = net.imagine(net.learned_initial_internal(batch["idxd"]), batch["vision"][:, 0], batch["motor"][:, 0], 8)
    source = torch.tensor([1, 2, 0])  # b + 1 mod B
    by_hand = (codec.decode(plain.motor[source, 3:]) - batch["joints"][:, 4:]).pow(2).mean().sqrt().item()
    assert scores["joint_rmse_deg_proprio_swap"] == pytest.approx(by_hand, rel=1e-6)
    assert scores["joint_rmse_deg_proprio_swap"] != pytest.approx(scores["joint_rmse_deg_from_reset"])
    assert scores["vision_mse_visual_swap"] != pytest.approx(scores["vision_mse_from_reset"])  # V still hears P
    one = coupling_scores(net, codec, {k: x[:1] for k, x in batch.items()}, reset_step=3)
    assert "joint_rmse_deg_proprio_swap" not in one  # no other sequence to swap with


def test_swap_recovery_tells_a_pathway_that_hears_the_other_from_one_that_does_not():
    net, codec, batch = tiny_network().double(), SoftmaxCodec(), batch_of(n=3, length=9)
    at = [2, 3, 5, 7]
    r = swap_recovery(net, codec, batch, swap_step=3, at=at)
    for name, layers, others in (("V", VISUAL_LAYERS, PROPRIO_LAYERS), ("P", PROPRIO_LAYERS, VISUAL_LAYERS)):
        for k in LAYERS:  # before the swap (t = 2) everything is this primitive's own
            assert r[name]["own"][k][0] == 0.0
        # the first swapped step of the fast layer is the source's (no lateral input reaches it yet)
        assert r[name]["source"][layers[0]][1] == pytest.approx(0.0, abs=1e-20)
        for k in layers:
            assert r[name]["own"][k][1] > 0
        assert r[name]["own"][others[0]][1] == pytest.approx(0.0, abs=1e-20)  # the far end has not heard yet
    with torch.no_grad():
        net.k_v2p.zero_()  # cut V_S -> P_S: a swapped P pathway can never come back
        cut = swap_recovery(net, codec, batch, swap_step=3, at=at)
    for k in PROPRIO_LAYERS:
        assert all(d == pytest.approx(0.0, abs=1e-20) for d in cut["P"]["source"][k][1:])  # from the swap on
    assert len(cut["P"]["joint_rmse_deg"]) == len(at)
    with pytest.raises(ValueError, match="at least 2 sequences"):
        swap_recovery(net, codec, {k: x[:1] for k, x in batch.items()}, swap_step=3, at=at)


def test_each_condition_is_recognised_on_the_layers_named_for_its_modality():
    net, codec = tiny_network().double(), SoftmaxCodec()
    train = batch_of(n=3, length=8)
    test = {**train, "labels": train["idxd"].view(-1, 1).expand(-1, 8).contiguous()}
    layers = {"vision": ["VS"], "motor": ["PF", "PS"]}
    targets = recognition_targets(net, train, ["a", "b", "a"], layers)
    assert targets["ers_vision"] is targets["entrain_vision"] and targets["ers_motor"] is targets["entrain_motor"]
    assert targets["ers_vision"].reference.layers == ("VS",)
    assert targets["entrain_motor"].reference.layers == ("PF", "PS")
    config = ERSConfig(window=2, iterations=2)
    mixed, results = experiment2_scores(net, codec, test, config, targets, steps=6)
    assert {"VS", "PF", "PS"} <= set(results["ers_motor"].activations)
    for condition in CONDITIONS:
        alone, _ = experiment2_scores(net, codec, test, config, targets[condition], [condition], steps=6)
        assert mixed[condition]["recognition_acc"] == alone[condition]["recognition_acc"], condition
        assert mixed[condition]["gesture_type_acc"] == alone[condition]["gesture_type_acc"], condition


def test_slow_layer_stats_see_a_saturated_slow_layer():
    net, codec, batch = tiny_network().double(), SoftmaxCodec(), batch_of(n=3, length=10)
    _, rollout = generation_scores(net, codec, batch, record=("VS", "PS"))
    alive = slow_layer_stats(rollout, start=3)
    with torch.no_grad():
        net.k_v2p.fill_(5.0)  # a huge common-mode lateral drive into P_S, as found after training
        net.proprio.b_s.fill_(50.0)
    _, rollout = generation_scores(net, codec, batch, record=("VS", "PS"))
    dead = slow_layer_stats(rollout, start=3)
    assert dead["PS"]["mean_abs_u"] > 10 * alive["PS"]["mean_abs_u"]
    assert dead["PS"]["across_primitive_std"] < 0.1 * alive["PS"]["across_primitive_std"]


def concatenated_test(train: dict[str, torch.Tensor], order: list[int]) -> dict[str, torch.Tensor]:
    """A test sequence made the way the ERS test set is: home frame, then each primitive's frames 1..T."""
    parts_v = [train["vision"][order[0], :1]] + [train["vision"][p, 1:] for p in order]
    parts_j = [train["joints"][order[0], :1]] + [train["joints"][p, 1:] for p in order]
    seg = train["vision"].shape[1] - 1
    labels = torch.tensor([order[0]] + [p for p in order for _ in range(seg)])
    return {"vision": torch.cat(parts_v)[None], "joints": torch.cat(parts_j)[None], "labels": labels[None]}


def test_replay_scores_are_zero_on_the_training_primitives_replayed_at_their_tempo():
    train = batch_of(3, 8)
    test = concatenated_test(train, [2, 0, 1])
    r = replay_scores(train, test)
    assert r["replay"]["vision_mse"] == pytest.approx(0.0, abs=1e-12)
    assert r["replay"]["joint_rmse_deg"] == pytest.approx(0.0, abs=1e-9)
    # the primitive-mean predictor, by hand: each segment against its primitive's mean joints
    j = test["joints"][0]
    errors = [
        j[1:8] - train["joints"][2].mean(0),
        j[8:15] - train["joints"][0].mean(0),
        j[15:] - train["joints"][1].mean(0),
    ]
    by_hand = torch.cat(errors).pow(2).mean().sqrt()
    assert r["primitive_mean"]["joint_rmse_deg"] == pytest.approx(float(by_hand))
    assert by_hand > 0


def test_replay_scores_see_a_time_shift_that_the_labels_do_not_tell():
    train = batch_of(3, 8)
    test = concatenated_test(train, [1, 2])
    late = dict(test)
    late["joints"] = torch.cat([test["joints"][:, :1], test["joints"][:, :-1]], 1)  # everything one step late
    late["vision"] = torch.cat([test["vision"][:, :1], test["vision"][:, :-1]], 1)
    r = replay_scores(train, late)["replay"]
    err = test["joints"][0, 1:] - late["joints"][0, 1:]
    assert r["joint_rmse_deg"] == pytest.approx(float(err.pow(2).mean().sqrt()))
    assert r["joint_rmse_deg"] > 0
    first = replay_scores(train, late, steps=5)["replay"]  # frames 1..5 only
    assert first["joint_rmse_deg"] == pytest.approx(float(err[:5].pow(2).mean().sqrt()))


def test_replay_scores_need_a_label_for_every_step():
    train = batch_of(3, 8)
    test = concatenated_test(train, [0, 1])
    test["labels"][0, 3] = -1
    with pytest.raises(ValueError, match="label of every test step"):
        replay_scores(train, test)
    test["labels"][0, 3] = 3
    with pytest.raises(ValueError, match="0..2"):
        replay_scores(train, test)


def replayed_states(generated: torch.Tensor, labels: torch.Tensor, steps: int, lag: int = 0) -> torch.Tensor:
    """(B, steps, ...) states of each step's primitive at its training frame (``lag`` steps late), by loops."""
    frame = training_frame_of(labels)
    out = torch.zeros(labels.shape[0], steps, *generated.shape[2:], dtype=generated.dtype)
    for b in range(labels.shape[0]):
        for t in range(steps):
            phi = min(max(int(frame[b, t]) - lag, 0), generated.shape[1] - 1)
            out[b, t] = generated[int(labels[b, t]), phi]
    return out


def test_state_distances_are_zero_along_the_observed_primitives_own_trajectory():
    torch.manual_seed(0)
    train = batch_of(3, 8)  # 8 frames: generated trajectories of 7 steps
    gen = {"VS": torch.randn(3, 7, 2, 3), "PS": torch.randn(3, 7, 4)}
    test = concatenated_test(train, [2, 0, 1])  # 22 frames
    labels = test["labels"]
    acts = {k: replayed_states(g, labels, 21) for k, g in gen.items()}
    d = state_distances(gen, acts, labels)
    frame = training_frame_of(labels)[0, :21]
    assert frame.tolist() == list(range(8)) + list(range(1, 8)) + list(range(1, 7))
    scored = [t for t in range(21) if frame[t] < 7]  # the home frame that ends a segment has no generated step
    for k, g in gen.items():
        assert d[k]["true"] == pytest.approx(0.0, abs=1e-12)
        assert d[k]["steps"] == len(scored)
        # the other two primitives at the same step, and the three pairs, by hand
        near, spread = [], []
        for t in scored:
            p, phi = int(labels[0, t]), int(frame[t])
            rms = [float((g[q, phi] - g[p, phi]).pow(2).mean().sqrt()) for q in range(3)]
            near.append(min(r for q, r in enumerate(rms) if q != p))
            pairs = [(a, b) for a in range(3) for b in range(3) if a != b]
            spread.append(sum(float((g[a, phi] - g[b, phi]).pow(2).mean().sqrt()) for a, b in pairs) / len(pairs))
        assert d[k]["nearest_other"] == pytest.approx(sum(near) / len(near))
        assert d[k]["spread"] == pytest.approx(sum(spread) / len(spread))
        assert d[k]["nearest_other"] > 0


def test_state_distances_see_states_that_lag_the_observed_primitive():
    torch.manual_seed(1)
    train = batch_of(3, 8)
    gen = {"PS": torch.randn(3, 7, 4)}
    labels = concatenated_test(train, [1, 2])["labels"]
    on_time = state_distances(gen, {"PS": replayed_states(gen["PS"], labels, 14)}, labels, skip=2)
    late = state_distances(gen, {"PS": replayed_states(gen["PS"], labels, 14, lag=1)}, labels, skip=2)
    assert on_time["PS"]["true"] == pytest.approx(0.0, abs=1e-12)
    assert late["PS"]["true"] > 0.1
    assert late["PS"]["steps"] == on_time["PS"]["steps"] == (7 - 2) + (6 - 2)  # skip drops 2 steps per segment
    with pytest.raises(ValueError, match="no step is scored"):
        state_distances(gen, {"PS": replayed_states(gen["PS"], labels, 14)}, labels, skip=20)
    bad = labels.clone()
    bad[0, 3] = 5
    with pytest.raises(ValueError, match="0..2"):
        state_distances(gen, {"PS": replayed_states(gen["PS"], labels, 14)}, bad)
    with pytest.raises(ValueError, match="layer PS is"):
        state_distances(gen, {"PS": torch.zeros(1, 14, 5)}, labels)


def test_segment_index_counts_runs_of_one_label():
    labels = torch.tensor([[4, 4, 4, 1, 1, 7], [0, 2, 2, 2, 2, 2]])
    assert segment_index(labels).tolist() == [[0, 0, 0, 1, 1, 2], [0, 1, 1, 1, 1, 1]]


def test_scores_by_segment_pool_each_primitive_of_the_sequences():
    codec = SoftmaxCodec()
    train = batch_of(2, 6)
    test = concatenated_test(train, [1, 0])  # frames 0..10: segment 0 = frames 0..5, segment 1 = 6..10
    test["motor"] = codec.encode(test["joints"])
    vision = test["vision"][:, 1:].clone()
    vision[:, 8:] += 0.5  # entry t predicts frame t+1: frames 9 and 10 (segment 1) off by 0.5
    result = SimpleNamespace(vision=vision, motor=test["motor"][:, 1:])  # the two fields it reads
    by = scores_by_segment(result, test, codec)
    assert by["vision_mse"][0] == pytest.approx(0.0, abs=1e-12)
    assert by["vision_mse"][1] == pytest.approx(0.25 * 2 / 5)  # 2 of segment 1's 5 frames
    decoded = codec.decode(test["motor"][:, 1:])
    err0 = (decoded[:, :5] - test["joints"][:, 1:6]).pow(2).mean().sqrt()  # frames 1..5
    assert by["joint_rmse_deg"][0] == pytest.approx(float(err0), rel=1e-6)


def test_segment_start_scores_run_each_later_primitive_as_a_fresh_sequence():
    torch.manual_seed(0)
    net, codec = tiny_network().double(), SoftmaxCodec()
    train = batch_of(3, 6)
    test = concatenated_test(train, [2, 0, 1])  # frames 0..15: segments 0..5, 6..10, 11..15
    test["motor"] = codec.encode(test["joints"])
    config = ERSConfig(window=2, iterations=2)
    scores = segment_start_scores(net, codec, test, config, ["entrain_vision", "ers_vision"])
    assert len(scores) == 2 and set(scores[0]) == {"entrain_vision", "ers_vision"}
    for k, first in ((1, 5), (2, 10)):  # segment k starts after frame `first`, its previous primitive's last
        v, m, j = (test[key][:, first : first + 6] for key in ("vision", "motor", "joints"))  # (1, 6, ...)
        fresh = entrain(net, v, m, "vision", steps=5)  # from neutral states, as a test sequence of its own
        by_hand = (codec.decode(fresh.motor) - j[:, 1:]).pow(2).mean().sqrt()
        assert scores[k - 1]["entrain_vision"]["joint_rmse_deg"] == pytest.approx(float(by_hand))
        assert scores[k - 1]["entrain_vision"]["vision_mse"] == pytest.approx(
            float((fresh.vision - v[:, 1:]).pow(2).mean())
        )
    within = scores_by_segment(entrain(net, test["vision"], test["motor"], "vision", steps=15), test, codec)
    assert within["joint_rmse_deg"][2] != pytest.approx(scores[1]["entrain_vision"]["joint_rmse_deg"])  # carried on
    two = {k: torch.cat([x, x]) for k, x in test.items()}  # two test sequences...
    two["labels"][1, 11:] = 0  # ...the second of two primitives only (its last two segments merge)
    with pytest.raises(ValueError, match="segment 3"):
        segment_start_scores(net, codec, two, config)

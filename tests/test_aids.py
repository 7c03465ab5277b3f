"""The training aids (pvmdnn.aids): each aid's effect on a batch, their checks and combination rules,
the rollouts with a mid-sequence reset or swap they run, and a seeded fit with quick.yaml's aids."""

from __future__ import annotations

import math

import pytest
import torch
from conftest import TINY_IMAGE, TINY_PROPRIO, TINY_VISUAL, smooth_sequences

from pvmdnn.aids import (
    AidedRollout,
    IntentionDropout,
    LrScales,
    PathwayReset,
    PathwaySwap,
    SlowStatePenalty,
    TeacherForcing,
    TrainingAids,
    VisionBiasFromData,
    drop_intentions,
    drop_removed_aids,
    random_partners,
)
from pvmdnn.cli import upgrade_run_config
from pvmdnn.lightning_module import PVMDNNModule
from pvmdnn.network import LAYERS, PROPRIO_LAYERS, VISUAL_LAYERS, State


def make_module(**kwargs) -> PVMDNNModule:
    torch.manual_seed(0)
    module = PVMDNNModule(TINY_IMAGE, 2, 10, 4, visual=TINY_VISUAL, proprio=TINY_PROPRIO, **kwargs)
    with torch.no_grad():
        for p in module.network.initial_states.values():
            p.normal_(0, 1.0)
    return module


def tiny_batch(n: int = 4, length: int = 7) -> dict[str, torch.Tensor]:
    vision, motor, _ = smooth_sequences(n, length, TINY_IMAGE)
    return {"vision": torch.from_numpy(vision), "motor": torch.from_numpy(motor).float(), "idxd": torch.arange(n) % 4}


def aided(module: PVMDNNModule, batch: dict[str, torch.Tensor], epoch: int = 0, **aids) -> AidedRollout:
    """The training pass of ``module`` on ``batch`` with the aids ``aids`` (TrainingAids' keys)."""
    return TrainingAids(**aids).rollout(module.network, batch, module.initial_states(batch), epoch)


def hand_made_u0(n: int = 3) -> dict[str, torch.Tensor]:
    """u^0 of n sequences, every value 1 (so a neutralised layer shows as 0)."""
    shapes = {"VF": (2, 3, 3), "VM": (2, 2, 2), "VS": (3, 1, 1), "PF": (5,), "PM": (4,), "PS": (3,)}
    return {k: torch.ones(n, *s) for k, s in shapes.items()}


# ---------------------------------------------------------------------- each aid on a hand-made example
def test_drop_intentions_follows_the_draw_on_a_hand_made_example():
    u0 = hand_made_u0()
    draw = torch.tensor([0.1, 0.3, 0.6])  # p = 0.5, both: r < 0.25 drops P, 0.25 <= r < 0.5 drops V, else none
    out = drop_intentions(u0, 0.5, draw=draw)
    dropped = {k: [bool((out[k][b] == 0).all()) for b in range(3)] for k in LAYERS}
    for k in PROPRIO_LAYERS:
        assert dropped[k] == [True, False, False]
    for k in VISUAL_LAYERS:
        assert dropped[k] == [False, True, False]
    visual = drop_intentions(u0, 0.5, return_masks=True, pathways="visual", draw=draw)
    assert visual["VS"].flatten().tolist() == [0.0, 0.0, 1.0] and visual["PS"].flatten().tolist() == [1.0] * 3
    proprio = drop_intentions(u0, 0.5, return_masks=True, pathways="proprioceptive", draw=draw)
    assert proprio["PS"].flatten().tolist() == [0.0, 0.0, 1.0] and proprio["VF"].flatten().tolist() == [1.0] * 3
    with pytest.raises(ValueError, match="pathways must be one of"):
        drop_intentions(u0, 0.5, pathways="vision", draw=draw)


def test_teacher_forcing_falls_linearly_to_zero_over_its_epochs():
    tf = TeacherForcing(0.5, 4)
    assert [tf.at(e) for e in (0, 1, 2, 4, 10)] == [0.5, 0.375, 0.25, 0.0, 0.0]
    assert TeacherForcing(0.3).at(1000) == 0.3  # no epochs: constant
    assert TeacherForcing().at(0) == 0.0  # the paper: pure closed loop


def test_intention_dropout_uses_one_draw_per_sequence_from_the_generator():
    u0 = hand_made_u0(8)
    out = IntentionDropout(0.6)(u0, torch.Generator().manual_seed(3))
    r = torch.rand(8, generator=torch.Generator().manual_seed(3))  # the same draw
    p_dropped = [bool((out["PS"][b] == 0).all()) for b in range(8)]
    v_dropped = [bool((out["VS"][b] == 0).all()) for b in range(8)]
    assert p_dropped == (r < 0.3).tolist() and v_dropped == ((r >= 0.3) & (r < 0.6)).tolist()
    state = torch.random.get_rng_state()
    assert IntentionDropout(0.0)(u0) is u0  # off: u^0 itself, and no draw taken
    assert torch.equal(torch.random.get_rng_state(), state)


def test_a_swap_leaves_the_rest_of_the_draw_to_the_reset():
    swap = PathwaySwap(0.6, "proprioceptive")
    draw = torch.tensor([0.1, 0.5, 0.7, 0.95])
    assert swap.masks(hand_made_u0(4), draw)["PS"].flatten().tolist() == [0.0, 0.0, 1.0, 1.0]
    torch.testing.assert_close(swap.rest(draw), torch.tensor([2.0, 2.0, 0.1, 0.35]))
    reset = PathwayReset(0.3, "visual").masks(hand_made_u0(4), swap.rest(draw))
    assert reset["VS"].flatten().tolist() == [1.0, 1.0, 0.0, 1.0]  # only the unswapped r - p_swap < p_reset
    assert swap.active(2) and not swap.active(1) and not PathwaySwap(0.0).active(8)


def test_random_partners_never_pair_a_sequence_with_itself():
    for seed in range(10):
        source = random_partners(5, generator=torch.Generator().manual_seed(seed))
        assert sorted(source.tolist()) == list(range(5)) and all(source[b] != b for b in range(5))


def test_the_slow_state_penalty_is_off_at_zero_and_asks_for_the_slow_layers():
    assert SlowStatePenalty(0.0).record == () and SlowStatePenalty(0.0)(None) is None
    assert SlowStatePenalty(0.5).record == ("VS", "PS")


def test_vision_bias_from_data_starts_the_output_bias_at_atanh_of_the_mean_pixel():
    module = make_module()
    frames = torch.full((2, 3, *TINY_IMAGE), 0.2)
    frames[0] = -0.2  # mean 0
    VisionBiasFromData(False).apply(module.network, frames + 0.5)
    assert float(module.network.visual.b_out.detach().abs().max()) == 0.0  # off: untouched
    VisionBiasFromData(True).apply(module.network, frames + 0.5)
    assert torch.allclose(module.network.visual.b_out, torch.tensor(math.atanh(0.5)))


def test_lr_scales_group_parameters_by_the_longest_matching_key():
    net = torch.nn.Sequential(torch.nn.Linear(2, 2), torch.nn.Linear(2, 1))
    scales = LrScales({"0": 2.0, "0.bias": 3.0}, (n for n, _ in net.named_parameters()))
    rest, layer0, bias0 = scales.groups(net.named_parameters())
    assert rest["params"] == [net[1].weight, net[1].bias] and "lr_scale" not in rest
    assert layer0 == {"params": [net[0].weight], "lr_scale": 2.0} and bias0 == {
        "params": [net[0].bias],
        "lr_scale": 3.0,
    }
    optimizer = LrScales.apply(torch.optim.SGD(scales.groups(net.named_parameters()), lr=0.1))
    assert [g["lr"] for g in optimizer.param_groups] == pytest.approx([0.1, 0.2, 0.3])
    with pytest.raises(ValueError, match="model.lr_scales: no parameter named '1.w'"):
        LrScales({"1.w": 2.0}, (n for n, _ in net.named_parameters()))


# ---------------------------------------------------------------------- moved from the module's tests
def test_intention_dropout_neutralises_one_pathway_per_dropped_sequence():
    module = make_module()
    u0 = module.network.learned_initial_internal(torch.arange(4).repeat(50))  # 200 sequences
    torch.manual_seed(1)
    out = drop_intentions(u0, 0.5)
    zero = {k: (out[k].flatten(1) == 0).all(1) for k in LAYERS}
    kept = {k: torch.equal(out[k][~zero[k]], u0[k][~zero[k]]) for k in LAYERS}
    assert all(kept.values())  # what is not dropped is the learned state itself
    p_dropped, v_dropped = zero["PS"], zero["VS"]
    for k in PROPRIO_LAYERS:
        assert torch.equal(zero[k], p_dropped)
    for k in VISUAL_LAYERS:
        assert torch.equal(zero[k], v_dropped)
    assert not (p_dropped & v_dropped).any()  # never both pathways
    assert 30 < p_dropped.sum() < 70 and 30 < v_dropped.sum() < 70  # about p/2 = 25% each of 200
    assert drop_intentions(u0, 0.0)["VS"].equal(u0["VS"])


@pytest.mark.parametrize("pathways, touched", [("visual", VISUAL_LAYERS), ("proprioceptive", PROPRIO_LAYERS)])
def test_aid_pathways_restricts_the_drop_to_one_pathway_at_the_full_probability(pathways, touched):
    module = make_module()
    u0 = module.network.learned_initial_internal(torch.arange(4).repeat(50))  # 200 sequences
    torch.manual_seed(4)
    keep = drop_intentions(u0, 0.5, return_masks=True, pathways=pathways)
    dropped = {k: keep[k].flatten() == 0 for k in LAYERS}
    for k in LAYERS:
        if k in touched:
            assert torch.equal(dropped[k], dropped[touched[0]])
        else:
            assert not dropped[k].any()  # the other pathway is never touched
    assert 70 < int(dropped[touched[0]].sum()) < 130  # about p = 50% of 200, not p/2


def test_aid_pathways_rejects_an_unknown_pathway():
    with pytest.raises(ValueError, match="model.aid_pathways must be one of"):
        make_module(aid_pathways="vision")
    with pytest.raises(ValueError, match="model.aid_pathways must be one of"):
        TrainingAids(aid_pathways="vision")


@pytest.mark.parametrize("aid", ["pathway_reset", "pathway_swap"])
def test_a_reset_or_a_swap_changes_the_training_pass_only_from_its_step_on(aid):
    module, batch = make_module(), tiny_batch(n=8)
    torch.manual_seed(0)
    r = aided(module, batch, **{aid: 1.0}).rollout
    torch.manual_seed(0)
    t_r = int(torch.randint(1, batch["vision"].shape[1] - 1, ()))
    plain = module.closed_loop(batch)
    torch.testing.assert_close(r.vision[:, :t_r], plain.vision[:, :t_r])
    torch.testing.assert_close(r.motor[:, :t_r], plain.motor[:, :t_r])
    changed = (r.motor[:, t_r:] - plain.motor[:, t_r:]).abs().flatten(1).amax(1) > 1e-6
    changed |= (r.vision[:, t_r:] - plain.vision[:, t_r:]).abs().flatten(1).amax(1) > 1e-6
    assert bool(changed.all())  # p = 1: every sequence has one pathway reset, or swapped for another sequence's


def test_intention_dropout_changes_the_training_loss_only():
    vision, motor, joints = smooth_sequences(4, 6, TINY_IMAGE)
    batch = {
        "vision": torch.from_numpy(vision),
        "motor": torch.from_numpy(motor).float(),
        "idxd": torch.arange(4),
    }
    plain, dropped = make_module(), make_module(intention_dropout=1.0)
    _, e_v0, e_p0 = plain.losses(batch)
    torch.manual_seed(0)
    e_v1, e_p1 = dropped.errors(batch, aided(dropped, batch, intention_dropout=1.0).rollout)
    assert not torch.allclose(e_v0 + e_p0, e_v1 + e_p1)
    _, e_v2, e_p2 = dropped.losses(batch)  # validation / generation: the learned states
    torch.testing.assert_close(e_v2, e_v0)
    torch.testing.assert_close(e_p2, e_p0)


@pytest.mark.parametrize("beta", [0.0, 0.5])
def test_a_rollout_split_at_t_r_with_nothing_reset_is_the_plain_rollout(beta):
    module, batch = make_module(), tiny_batch()
    net, steps = module.network, batch["vision"].shape[1] - 1
    u0 = net.learned_initial_internal(batch["idxd"])
    plain = net.rollout(u0, steps, "closed", batch["vision"], batch["motor"], "all", teacher_forcing=beta)
    split = net.rollout_with_reset(u0, steps, batch["vision"], batch["motor"], 3, {}, "all", teacher_forcing=beta)
    torch.testing.assert_close(split.vision, plain.vision)
    torch.testing.assert_close(split.motor_log, plain.motor_log)
    for k in LAYERS:
        torch.testing.assert_close(split.activations[k], plain.activations[k])


def test_rollout_with_reset_restarts_exactly_the_masked_pathway_from_neutral_at_t_r():
    module, batch = make_module(), tiny_batch(n=40)
    net, steps, t_r = module.network, batch["vision"].shape[1] - 1, 3
    u0 = net.learned_initial_internal(batch["idxd"])
    torch.manual_seed(3)
    keep = drop_intentions(u0, 1.0, return_masks=True)
    out = net.rollout_with_reset(u0, steps, batch["vision"], batch["motor"], t_r, keep)
    plain = net.rollout(u0, t_r, "closed", batch["vision"], batch["motor"], "all")
    torch.testing.assert_close(out.vision[:, :t_r], plain.vision)  # nothing changes before t_r
    # The two possible continuations, built from the plain rollout's recorded state after step t_r - 1.
    u = {k: x[:, -1] for k, x in plain.internal.items()}
    v = {k: x[:, -1] for k, x in plain.activations.items()}
    first = (plain.vision[:, -1].unsqueeze(1), plain.motor[:, -1].unsqueeze(1))
    cont = {}
    for name, layers in (("P", PROPRIO_LAYERS), ("V", VISUAL_LAYERS)):
        st = State(
            {k: x * 0 if k in layers else x for k, x in u.items()},
            {k: x * 0 if k in layers else x for k, x in v.items()},
        )
        cont[name] = net.rollout(st, steps - t_r, "closed", *first)
    close = {
        name: ((out.vision[:, t_r:] - r.vision).abs().flatten(1).amax(1) < 1e-5)
        & ((out.motor[:, t_r:] - r.motor).abs().flatten(1).amax(1) < 1e-5)
        for name, r in cont.items()
    }
    assert bool((close["P"] ^ close["V"]).all())  # every sequence: exactly one pathway was reset (p = 1)
    assert torch.equal(close["P"], keep["PS"].flatten() == 0)
    assert 8 < int(close["P"].sum()) < 32  # about half each


@pytest.mark.parametrize("aid", ["pathway_reset", "pathway_swap"])
def test_a_mid_sequence_reset_or_swap_trains_through_both_parts_as_the_reference_does(aid):
    batch = tiny_batch()
    grads = {}
    for impl in ("reference", "fast"):
        module = make_module(impl=impl, **{aid: 1.0}).double()
        b = {k: x.double() if x.is_floating_point() else x for k, x in batch.items()}
        torch.manual_seed(5)
        e_v, e_p = module.errors(b, aided(module, b, teacher_forcing=0.3, **{aid: 1.0}).rollout)
        (e_v + e_p).backward()
        grads[impl] = {n: p.grad.clone() for n, p in module.named_parameters() if p.grad is not None}
    assert grads["fast"].keys() == grads["reference"].keys()
    assert any(k.startswith("network.initial_states") for k in grads["fast"])
    for n, g in grads["reference"].items():
        torch.testing.assert_close(grads["fast"][n], g, rtol=1e-7, atol=1e-9, msg=n)


def test_a_full_swap_at_t_r_continues_the_source_sequence_exactly():
    # Both pathways of every sequence swapped for sequence source[b]'s: from t_r on, b's rollout is source[b]'s.
    module, batch = make_module(), tiny_batch(n=4)
    net, steps, t_r = module.network, batch["vision"].shape[1] - 1, 3
    u0 = net.learned_initial_internal(batch["idxd"])
    source = torch.tensor([2, 3, 1, 0])
    keep = {k: torch.zeros(4, *([1] * (x.dim() - 1))) for k, x in u0.items()}
    out = net.rollout_with_reset(u0, steps, batch["vision"], batch["motor"], t_r, keep, "all", source=source)
    plain = net.rollout(u0, steps, "closed", batch["vision"], batch["motor"], "all")
    torch.testing.assert_close(out.vision[:, :t_r], plain.vision[:, :t_r])
    torch.testing.assert_close(out.vision[:, t_r:], plain.vision[source, t_r:])
    torch.testing.assert_close(out.motor_log[:, t_r:], plain.motor_log[source, t_r:])
    for k in LAYERS:
        torch.testing.assert_close(out.activations[k][:, t_r:], plain.activations[k][source, t_r:])
    # swapping with itself changes nothing
    same = net.rollout_with_reset(u0, steps, batch["vision"], batch["motor"], t_r, keep, source=torch.arange(4))
    torch.testing.assert_close(same.vision, plain.vision)
    torch.testing.assert_close(same.motor_log, plain.motor_log)


def test_a_pathway_swap_moves_one_pathway_to_another_sequence_and_the_other_pathway_must_pull_it_back():
    module, batch = make_module(), tiny_batch(n=4, length=9)
    net, steps, t_r = module.network, batch["vision"].shape[1] - 1, 3
    u0 = net.learned_initial_internal(batch["idxd"])
    source = torch.tensor([1, 2, 3, 0])
    ones = {k: torch.ones(4, *([1] * (x.dim() - 1))) for k, x in u0.items()}
    keep = {k: m * 0 if k in PROPRIO_LAYERS else m for k, m in ones.items()}  # swap the P pathway only
    out = net.rollout_with_reset(u0, steps, batch["vision"], batch["motor"], t_r, keep, "all", source=source)
    plain = net.rollout(u0, steps, "closed", batch["vision"], batch["motor"], "all")
    # the first step after the swap: P_F reads only its own pathway and P_M, so it is the source's exactly
    # (its lateral input from V_S arrives one layer up, at P_S); V_F, far from P_S, still is this sequence's
    torch.testing.assert_close(out.activations["PF"][:, t_r], plain.activations["PF"][source, t_r])
    torch.testing.assert_close(out.activations["VF"][:, t_r], plain.activations["VF"][:, t_r])
    # P_S then mixes the source's own state with this sequence's V_S: neither sequence's P_S
    assert not torch.allclose(out.activations["PS"][:, t_r], plain.activations["PS"][source, t_r])
    assert not torch.allclose(out.activations["PS"][:, t_r], plain.activations["PS"][:, t_r])


def test_rollout_with_reset_checks_the_reset_step():
    module, batch = make_module(), tiny_batch()
    u0 = module.network.learned_initial_internal(batch["idxd"])
    with pytest.raises(ValueError, match="reset_step must be in"):
        module.network.rollout_with_reset(u0, 6, batch["vision"], batch["motor"], 6, {})


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("intention_dropout", 1.2),
        ("teacher_forcing", -0.1),
        ("pathway_reset", 2.0),
        ("pathway_swap", 1.5),
        ("slow_state_penalty", -1.0),
        ("teacher_forcing_epochs", 0),
    ],
)
def test_training_aid_values_are_checked(key, value):
    with pytest.raises(ValueError, match=f"model.{key} must be"):
        make_module(**{key: value})
    with pytest.raises(ValueError, match=f"model.{key} must be"):
        TrainingAids(**{key: value})


def test_the_error_names_the_key_and_the_range():
    with pytest.raises(ValueError, match=r"^model.intention_dropout must be in \[0, 1\], got 1.5$"):
        IntentionDropout(1.5)


def test_the_slow_state_penalty_is_the_mean_square_of_the_slow_internal_states_and_trains_them():
    module, batch = make_module(slow_state_penalty=0.5), tiny_batch()
    rollout, _, _ = module.losses(batch, record=("VS", "PS"))
    steps = batch["vision"].shape[1] - 1
    by_hand = (
        sum(rollout.internal[k][b, t].pow(2).mean() for k in ("VS", "PS") for b in range(4) for t in range(steps)) / 4
    )
    torch.testing.assert_close(SlowStatePenalty.activity(rollout), by_hand)
    out = aided(module, batch, slow_state_penalty=0.5)  # the training pass records V_S, P_S itself
    torch.testing.assert_close(out.penalty, 0.5 * by_hand)
    out.penalty.backward()
    assert module.network.initial_states["PS"].grad.abs().sum() > 0  # it reaches the slow states' causes


def test_a_swap_and_a_reset_combine_on_disjoint_sequences_and_pathways():
    """aid_pathways {pathway_swap: proprioceptive, pathway_reset: visual}: P swapped or V reset, never both."""
    aids = {"pathway_swap": "proprioceptive", "pathway_reset": "visual"}
    module, batch = make_module(), tiny_batch(n=40)
    net, (vision, motor), n = module.network, (batch["vision"], batch["motor"]), 40
    steps = vision.shape[1] - 1
    torch.manual_seed(5)
    out = aided(module, batch, pathway_swap=0.5, pathway_reset=0.5, aid_pathways=aids).rollout
    torch.manual_seed(5)  # the same draws, in the same order
    t_r = int(torch.randint(1, steps, ()))
    swapped = torch.rand(n) < 0.5  # p_swap + p_reset = 1: every other sequence has V reset
    source = random_partners(n, vision.device)
    assert 5 < int(swapped.sum()) < 35
    plain = net.rollout(net.learned_initial_internal(batch["idxd"]), t_r, "closed", vision, motor, "all")
    m = swapped.float()
    u, v = {}, {}
    for k in LAYERS:
        for name, x in (("u", plain.internal[k][:, -1]), ("v", plain.activations[k][:, -1])):
            mk = m.view(-1, *([1] * (x.dim() - 1)))
            (u if name == "u" else v)[k] = x * (1 - mk) + x[source] * mk if k in PROPRIO_LAYERS else x * mk
    m_in = torch.where(swapped.view(-1, 1, 1), plain.motor[:, -1][source], plain.motor[:, -1])
    rest = net.rollout(State(u, v), steps - t_r, "closed", plain.vision[:, -1:], m_in.unsqueeze(1))
    torch.testing.assert_close(out.vision[:, :t_r], plain.vision)
    torch.testing.assert_close(out.vision[:, t_r:], rest.vision)
    torch.testing.assert_close(out.motor_log[:, t_r:], rest.motor_log)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"pathway_swap": 0.5, "pathway_reset": 0.5}, "only be combined on different pathways"),
        (
            {"pathway_swap": 0.5, "pathway_reset": 0.5, "aid_pathways": {"pathway_swap": "visual"}},
            "only be combined on different pathways",
        ),
        (
            {
                "pathway_swap": 0.6,
                "pathway_reset": 0.5,
                "aid_pathways": {"pathway_swap": "visual", "pathway_reset": "proprioceptive"},
            },
            r"pathway_swap \+ model.pathway_reset must be <= 1",
        ),
        ({"aid_pathways": {"swap": "visual"}}, "unknown aids"),
        ({"aid_pathways": {"fast_reset": "visual"}}, "unknown aids"),
        ({"aid_pathways": {"pathway_swap": "vision"}}, "model.aid_pathways.pathway_swap must be one of"),
    ],
)
def test_aid_combinations_are_checked(kwargs, match):
    with pytest.raises(ValueError, match=match):
        make_module(**kwargs)


def test_aid_pathways_per_aid():
    aids = make_module(aid_pathways={"pathway_swap": "proprioceptive"}).aids
    assert aids.pathways_for("pathway_swap") == "proprioceptive" and aids.pathway_swap.pathways == "proprioceptive"
    assert aids.pathways_for("intention_dropout") == "both"
    assert TrainingAids(aid_pathways="visual").pathway_reset.pathways == "visual"


# ---------------------------------------------------------------------- the removed aids
def test_removed_aids_are_gone_and_an_old_config_with_them_at_zero_still_loads():
    with pytest.raises(TypeError):
        make_module(fast_reset=0.5)
    config = {"model": {"init_args": {"fast_reset": 0.0, "sequence_chain": 0.0, "pathway_swap": 0.5}}}
    assert upgrade_run_config(config)
    assert config["model"]["init_args"] == {"pathway_swap": 0.5}
    assert not upgrade_run_config(config)  # nothing left to change
    with pytest.raises(ValueError, match=r"runs/x/config.yaml: model.sequence_chain = 0.5: .* removed"):
        upgrade_run_config({"model": {"init_args": {"sequence_chain": 0.5}}}, "runs/x/config.yaml")
    saved = {"fast_reset": 0.0, "vision_weight": 1.0}
    assert drop_removed_aids(saved, "here") and saved == {"vision_weight": 1.0}


def test_a_checkpoint_of_a_removed_aid_left_on_is_refused(tmp_path):
    module = make_module()
    checkpoint = {"state_dict": module.state_dict(), "hyper_parameters": {**module.hparams, "fast_reset": 0.0}}
    module.on_load_checkpoint(checkpoint)  # at 0: the same training as this version's
    checkpoint["hyper_parameters"]["fast_reset"] = 0.2
    with pytest.raises(ValueError, match="model.fast_reset = 0.2"):
        module.on_load_checkpoint(checkpoint)


# ---------------------------------------------------------------------- the aids together
QUICK_AIDS = {  # configs/quick.yaml's aid settings
    "intention_dropout": 0.1,
    "teacher_forcing": 0.5,
    "teacher_forcing_epochs": 320,
    "pathway_swap": 0.5,
    "aid_pathways": {"pathway_swap": "proprioceptive", "intention_dropout": "both"},
    "slow_state_penalty": 0.01,
    "lr_scales": {"network.visual": 1.43, "network.initial_states": 1.43},
}


def test_the_draws_come_from_the_generator_given_or_the_global_one_in_the_same_order():
    module, batch = make_module(), tiny_batch(n=6)
    aids = TrainingAids(**{k: v for k, v in QUICK_AIDS.items() if k != "lr_scales"})
    net, u0 = module.network, module.initial_states(batch)
    given = aids.rollout(net, batch, u0, 0, torch.Generator().manual_seed(9))
    again = aids.rollout(net, batch, u0, 0, torch.Generator().manual_seed(9))
    torch.manual_seed(9)
    global_one = aids.rollout(net, batch, u0, 0)
    for other in (again, global_one):
        torch.testing.assert_close(other.rollout.vision, given.rollout.vision)
        torch.testing.assert_close(other.rollout.motor_log, given.rollout.motor_log)
        torch.testing.assert_close(other.penalty, given.penalty)
    assert given.teacher_forcing == 0.5 and aids.rollout(net, batch, u0, 160).teacher_forcing == 0.25


def seeded_fit(aids: dict, steps: int = 6) -> list[float]:
    """train/loss of each step of a seeded tiny fit (batches of 4 of 8 sequences, shuffled)."""
    import lightning as L
    from torch.utils.data import DataLoader

    vision, motor, joints = smooth_sequences(8, 7, TINY_IMAGE)
    items = [
        {"vision": torch.from_numpy(vision[i]), "motor": torch.from_numpy(motor[i]).float(),
         "joints": torch.from_numpy(joints[i]).float(), "idxd": torch.tensor(i)}
        for i in range(8)
    ]  # fmt: skip
    L.seed_everything(0, verbose=False)
    module = PVMDNNModule(TINY_IMAGE, 2, 10, 8, visual=TINY_VISUAL, proprio=TINY_PROPRIO, motor_weight=50.0, **aids)
    losses: list[float] = []

    class Record(L.Callback):
        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            losses.append(float(outputs["loss"]))

    trainer = L.Trainer(
        max_steps=steps, logger=False, enable_checkpointing=False, enable_progress_bar=False,
        enable_model_summary=False, accelerator="cpu", callbacks=[Record()],
    )  # fmt: skip
    trainer.fit(module, DataLoader(items, batch_size=4, shuffle=True))
    return losses


def test_a_seeded_fit_with_quick_yamls_aids_repeats_and_the_aids_change_it():
    first, again = seeded_fit(QUICK_AIDS), seeded_fit(QUICK_AIDS)
    assert len(first) == 6 and all(math.isfinite(x) for x in first)
    assert first == again  # the same draws in the same order, run to run
    plain = seeded_fit({})
    assert plain != first

"""PVMDNNModule's training aids: neutral-intention dropout, mid-sequence pathway resets, teacher forcing."""

from __future__ import annotations

from functools import partial

import pytest
import torch
from conftest import TINY_IMAGE, TINY_PROPRIO, TINY_VISUAL, smooth_sequences

from pvmdnn.lightning_module import PVMDNNModule
from pvmdnn.network import FAST_LAYERS, LAYERS, PROPRIO_LAYERS, VISUAL_LAYERS, State


def make_module(**kwargs) -> PVMDNNModule:
    torch.manual_seed(0)
    module = PVMDNNModule(TINY_IMAGE, 2, 10, 4, visual=TINY_VISUAL, proprio=TINY_PROPRIO, **kwargs)
    with torch.no_grad():
        for p in module.network.initial_states.values():
            p.normal_(0, 1.0)
    return module


def test_intention_dropout_neutralises_one_pathway_per_dropped_sequence():
    module = make_module()
    u0 = module.network.learned_initial_internal(torch.arange(4).repeat(50))  # 200 sequences
    torch.manual_seed(1)
    out = PVMDNNModule.drop_intentions(u0, 0.5)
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
    assert PVMDNNModule.drop_intentions(u0, 0.0)["VS"].equal(u0["VS"])


@pytest.mark.parametrize("pathways, touched", [("visual", VISUAL_LAYERS), ("proprioceptive", PROPRIO_LAYERS)])
def test_aid_pathways_restricts_the_drop_to_one_pathway_at_the_full_probability(pathways, touched):
    module = make_module()
    u0 = module.network.learned_initial_internal(torch.arange(4).repeat(50))  # 200 sequences
    torch.manual_seed(4)
    keep = PVMDNNModule.drop_intentions(u0, 0.5, return_masks=True, pathways=pathways)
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


def test_a_fast_reset_mask_spares_the_slow_layers():
    module = make_module()
    u0 = module.network.learned_initial_internal(torch.arange(4).repeat(50))
    torch.manual_seed(2)
    keep = PVMDNNModule.drop_intentions(u0, 0.6, return_masks=True, layers=FAST_LAYERS)
    assert bool((keep["VS"] == 1).all()) and bool((keep["PS"] == 1).all())
    reset_v, reset_p = keep["VF"].flatten() == 0, keep["PF"].flatten() == 0
    assert torch.equal(keep["VM"].flatten() == 0, reset_v) and torch.equal(keep["PM"].flatten() == 0, reset_p)
    assert not (reset_v & reset_p).any() and 40 < int(reset_v.sum()) < 80 and 40 < int(reset_p.sum()) < 80


@pytest.mark.parametrize("aid", ["fast_reset", "pathway_swap"])
def test_a_fast_reset_or_a_swap_changes_the_training_pass_only_from_its_step_on(aid):
    module, batch = make_module(**{aid: 1.0}), tiny_batch(n=8)
    torch.manual_seed(0)
    r = module.closed_loop(batch, **{aid: 1.0})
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
    _, e_v1, e_p1 = dropped.losses(batch, intention_dropout=1.0)
    assert not torch.allclose(e_v0 + e_p0, e_v1 + e_p1)
    _, e_v2, e_p2 = dropped.losses(batch)  # validation / generation: the learned states
    torch.testing.assert_close(e_v2, e_v0)
    torch.testing.assert_close(e_p2, e_p0)


def tiny_batch(n: int = 4, length: int = 7) -> dict[str, torch.Tensor]:
    vision, motor, _ = smooth_sequences(n, length, TINY_IMAGE)
    return {"vision": torch.from_numpy(vision), "motor": torch.from_numpy(motor).float(), "idxd": torch.arange(n) % 4}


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
    keep = PVMDNNModule.drop_intentions(u0, 1.0, return_masks=True)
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


@pytest.mark.parametrize("aid", ["pathway_reset", "pathway_swap", "sequence_chain"])
def test_a_mid_sequence_reset_or_swap_trains_through_both_parts_as_the_reference_does(aid):
    batch = tiny_batch()
    grads = {}
    for impl in ("reference", "fast"):
        module = make_module(impl=impl, **{aid: 1.0}).double()
        b = {k: x.double() if x.is_floating_point() else x for k, x in batch.items()}
        torch.manual_seed(5)
        _, e_v, e_p = module.losses(b, teacher_forcing=0.3, **{aid: 1.0})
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


def test_a_chained_rollout_reinitialised_at_the_seam_runs_the_following_sequence_exactly():
    module, first, second = make_module(), tiny_batch(n=4), tiny_batch(n=4)
    net, seam = module.network, first["vision"].shape[1] - 1
    second = {k: x.roll(1, 0) for k, x in second.items()}  # a different primitive follows each sequence
    # joined frames whose seam frame is the following sequence's frame 0 (the home frame, for primitives)
    vision = torch.cat([first["vision"][:, :seam], second["vision"]], 1)
    motor = torch.cat([first["motor"][:, :seam], second["motor"]], 1)
    u0, u_next = net.learned_initial_internal(first["idxd"]), net.learned_initial_internal(second["idxd"])
    ones = {k: torch.ones(4, *([1] * (x.dim() - 1))) for k, x in u0.items()}
    fresh = net.rollout_chained(u0, u_next, vision, motor, seam, {k: m * 0 for k, m in ones.items()}, "all")
    plain_first = net.rollout(u0, seam, "closed", first["vision"], first["motor"], "all")
    plain_next = net.rollout(u_next, second["vision"].shape[1] - 1, "closed", second["vision"], second["motor"], "all")
    assert fresh.vision.shape[1] == vision.shape[1] - 1
    torch.testing.assert_close(fresh.vision[:, :seam], plain_first.vision)
    torch.testing.assert_close(fresh.vision[:, seam:], plain_next.vision)
    torch.testing.assert_close(fresh.motor_log[:, seam:], plain_next.motor_log)
    # nothing re-initialised: one uninterrupted closed loop over the joined frames
    kept = net.rollout_chained(u0, u_next, vision, motor, seam, ones, "all")
    plain = net.rollout(u0, vision.shape[1] - 1, "closed", vision, motor, "all")
    torch.testing.assert_close(kept.vision, plain.vision)
    torch.testing.assert_close(kept.motor_log, plain.motor_log)
    # only the visual pathway re-initialised: V_F's first step after the seam is the following sequence's
    # (it reads V_M and its input frame, not P_S), while the proprioceptive pathway carries on
    v_only = {k: m if k in PROPRIO_LAYERS else m * 0 for k, m in ones.items()}
    mixed = net.rollout_chained(u0, u_next, vision, motor, seam, v_only, "all")
    torch.testing.assert_close(mixed.activations["VF"][:, seam], plain_next.activations["VF"][:, 0])
    torch.testing.assert_close(mixed.activations["PF"][:, seam], plain.activations["PF"][:, seam])
    with pytest.raises(ValueError, match="seam must be in"):
        net.rollout_chained(u0, u_next, vision, motor, vision.shape[1] - 1, ones)


def test_sequence_chain_trains_on_joined_pairs_of_the_batch():
    module, batch = make_module(sequence_chain=1.0), tiny_batch(n=4)
    length = batch["vision"].shape[1]
    torch.manual_seed(3)
    rollout, target_v, target_m = module.chained_loop(batch)
    assert rollout.vision.shape[1] == target_v.shape[1] == target_m.shape[1] == 2 * length - 2
    torch.testing.assert_close(target_v[:, : length - 1], batch["vision"][:, 1:])
    tails = target_v[:, length - 1 :]  # the appended sequence's frames 1..L-1: another sequence of the batch
    partner = [[torch.equal(tails[b], batch["vision"][c, 1:]) for c in range(4)] for b in range(4)]
    assert all(sum(row) == 1 and not row[b] for b, row in enumerate(partner))
    torch.manual_seed(3)
    _, e_v, _ = module.losses(batch, sequence_chain=1.0)
    plain = module.losses(batch)[1]
    assert float(e_v.detach()) > float(plain.detach())  # summed over twice the steps
    assert make_module().sequence_chain == 0.0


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
        ("fast_reset", -1.0),
        ("pathway_swap", 1.5),
        ("sequence_chain", -0.5),
        ("slow_state_penalty", -1.0),
    ],
)
def test_training_aid_values_are_checked(key, value):
    with pytest.raises(ValueError, match=f"model.{key} must be"):
        make_module(**{key: value})


@pytest.mark.parametrize("layers", [["VS", "QQ"], {"touch": ["VS"]}, {"motor": []}])
def test_recognition_layers_are_checked(layers):
    with pytest.raises(ValueError, match="model.recognition_layers"):
        make_module(recognition_layers=layers)


def test_the_slow_state_penalty_is_the_mean_square_of_the_slow_internal_states_and_trains_them():
    module, batch = make_module(slow_state_penalty=0.5), tiny_batch()
    rollout, _, _ = module.losses(batch, record=("VS", "PS"))
    steps = batch["vision"].shape[1] - 1
    by_hand = (
        sum(rollout.internal[k][b, t].pow(2).mean() for k in ("VS", "PS") for b in range(4) for t in range(steps)) / 4
    )
    torch.testing.assert_close(PVMDNNModule.slow_state_activity(rollout), by_hand)
    penalty = PVMDNNModule.slow_state_activity(rollout)
    penalty.backward()
    assert module.network.initial_states["PS"].grad.abs().sum() > 0  # it reaches the slow states' causes


def test_lr_scales_give_a_parameter_its_own_learning_rate_under_the_schedule():
    module = make_module(lr_scales={"network.k_v2p": 0.1})
    module.optimizer_factory = partial(torch.optim.Adam, lr=0.01)
    module.lr_scheduler_factory = partial(torch.optim.lr_scheduler.StepLR, step_size=1, gamma=0.5)
    out = module.configure_optimizers()
    opt, sched = out["optimizer"], out["lr_scheduler"]["scheduler"]
    rest, lateral = opt.param_groups
    assert lateral["params"] == [module.network.k_v2p] and lateral["lr"] == pytest.approx(0.001)
    assert rest["lr"] == pytest.approx(0.01) and all(p is not module.network.k_v2p for p in rest["params"])
    assert sum(len(g["params"]) for g in opt.param_groups) == len(list(module.parameters()))
    # Adam's first step moves each weight by about lr: the scaled kernel moves a tenth as far as k_p2v
    _, e_v, e_p = module.losses(tiny_batch())
    (e_v + e_p).backward()
    start = {n: p.detach().clone() for n, p in module.named_parameters()}
    opt.step()
    moved = {k: (dict(module.named_parameters())[k] - start[k]).abs().max().item() for k in start}
    assert moved["network.k_v2p"] == pytest.approx(0.001, rel=1e-3)
    assert moved["network.k_p2v"] == pytest.approx(0.01, rel=1e-3)
    sched.step()  # the schedule scales both groups alike
    assert lateral["lr"] == pytest.approx(0.0005) and rest["lr"] == pytest.approx(0.005)


def test_lr_scales_take_a_module_prefix_and_the_longest_key_wins():
    module = make_module(lr_scales={"network.visual": 2.0, "network.visual.k_out": 0.5, "network.initial_states.VS": 3})
    module.optimizer_factory = partial(torch.optim.Adam, lr=0.01)
    opt = module.configure_optimizers()
    rest, visual, k_out, vs0 = opt.param_groups
    net = module.network
    named_visual = {id(p) for n, p in net.visual.named_parameters() if n != "k_out"}
    assert {id(p) for p in visual["params"]} == named_visual and visual["lr"] == pytest.approx(0.02)
    assert k_out["params"] == [net.visual.k_out] and k_out["lr"] == pytest.approx(0.005)
    assert vs0["params"] == [net.initial_states["VS"]] and vs0["lr"] == pytest.approx(0.03)
    assert rest["lr"] == pytest.approx(0.01)
    in_rest = {id(p) for p in rest["params"]}
    assert not in_rest & named_visual and id(net.proprio.w_in) in in_rest
    assert id(net.initial_states["VF"]) in in_rest  # "network.visual" is no prefix of network.initial_states.VF
    assert sum(len(g["params"]) for g in opt.param_groups) == len(list(module.parameters()))


@pytest.mark.parametrize("scales", [{"network.nope": 0.1}, {"network.k_v2p": 0.0}, {"network.vis": 2.0}])
def test_lr_scales_are_checked(scales):
    with pytest.raises(ValueError, match="model.lr_scales"):
        make_module(lr_scales=scales)


def tiny_test_datamodule(tmp_path, labelled: bool = True):
    """Three smooth training sequences and one test sequence: the home frame, then primitives 2 and 0."""
    import numpy as np

    from datamodules import SequenceDataModule
    from datamodules.sequences import save_sequences

    vision, motor, joints = smooth_sequences(3, 6, TINY_IMAGE)
    train = save_sequences(tmp_path / "train.npz", vision=vision, motor=motor, joints=joints)
    order = [2, 0]  # one test sequence: the home frame, then primitives 2 and 0
    test = {
        "vision": np.concatenate([vision[2, :1], vision[2, 1:], vision[0, 1:]])[None],
        "motor": np.concatenate([motor[2, :1], motor[2, 1:], motor[0, 1:]])[None],
        "joints": np.concatenate([joints[2, :1], joints[2, 1:], joints[0, 1:]])[None],
    }
    if labelled:
        test["labels"] = np.array([[order[0]] + [p for p in order for _ in range(5)]])
    path = save_sequences(tmp_path / "test.npz", **test)
    return SequenceDataModule(train_path=str(train), test_path=str(path))


def three_test_sequences_datamodule(tmp_path, batch_size: int | None):
    """Three smooth training sequences and three labelled test sequences, each two of them joined."""
    import numpy as np

    from datamodules import SequenceDataModule
    from datamodules.sequences import save_sequences

    vision, motor, joints = smooth_sequences(3, 6, TINY_IMAGE)
    train = save_sequences(tmp_path / "train.npz", vision=vision, motor=motor, joints=joints)
    orders = [(2, 0), (1, 2), (0, 1)]
    test = {
        key: np.stack([np.concatenate([x[a, :1], x[a, 1:], x[b, 1:]]) for a, b in orders])
        for key, x in (("vision", vision), ("motor", motor), ("joints", joints))
    }
    test["labels"] = np.array([[a] + [p for p in (a, b) for _ in range(5)] for a, b in orders])
    path = save_sequences(tmp_path / "test.npz", **test)
    return SequenceDataModule(train_path=str(train), test_path=str(path), batch_size=batch_size)


def tiny_test_metrics(dm, test_steps: int = 4, **ers) -> dict[str, float]:
    """``trainer.test`` of an untrained tiny module with the given ERS settings."""
    import lightning as L

    module = make_module(ers={"window": 2, "iterations": 1, **ers}, test_steps=test_steps)
    trainer = L.Trainer(
        inference_mode=False, logger=False, enable_checkpointing=False, enable_progress_bar=False, accelerator="cpu"
    )
    trainer.test(module, datamodule=dm, verbose=False)
    return {k: float(v) for k, v in trainer.callback_metrics.items()}


@pytest.mark.parametrize("labelled", [True, False])
def test_trainer_test_logs_the_replay_yardsticks_only_where_every_step_is_labelled(tmp_path, labelled):
    metrics = tiny_test_metrics(tiny_test_datamodule(tmp_path, labelled))
    assert "test/ers_vision/joint_rmse_deg" in metrics
    replay = {k for k in metrics if k.startswith(("test/replay/", "test/primitive_mean/"))}
    if labelled:  # the test sequence is made of the training sequences at their tempo: replay is exact
        assert replay == {
            f"test/{p}/{m}" for p in ("replay", "primitive_mean") for m in ("vision_mse", "joint_rmse_deg")
        }
        assert float(metrics["test/replay/joint_rmse_deg"]) == pytest.approx(0.0, abs=1e-6)
        assert float(metrics["test/primitive_mean/joint_rmse_deg"]) > 0
    else:
        assert replay == set()


def test_trainer_test_scores_pool_over_batches_like_one_batch(tmp_path):
    """Test batches of 2 and 1 sequences give the scores of one batch of all 3 (not a mean of batch means)."""
    from pvmdnn.evaluation import experiment2_scores

    settings = {"test_steps": 8, "window": 3, "iterations": 2}
    whole = tiny_test_metrics(three_test_sequences_datamodule(tmp_path / "a", None), **settings)
    split = tiny_test_metrics(three_test_sequences_datamodule(tmp_path / "b", 2), **settings)
    assert whole.keys() == split.keys() and len(whole) == 22  # 4 x 4 metrics, 2 ers_iterations, 2 x 2 yardsticks
    for key, value in whole.items():
        assert split[key] == pytest.approx(value, rel=1e-5, abs=1e-7), key
    # the batches' own scores differ, and their plain mean is not the pooled score
    dm = three_test_sequences_datamodule(tmp_path / "c", 2)
    dm.setup("test")
    module = make_module(ers={"window": 3, "iterations": 2}, test_steps=8)
    parts = [
        experiment2_scores(module.network, module.codec, b, module.ers_config, None, ["entrain_vision"], 8)[0]
        for b in dm.test_dataloader()
    ]
    means = [p["entrain_vision"]["joint_rmse_deg"] for p in parts]
    assert len(means) == 2 and sum(means) / 2 != pytest.approx(whole["test/entrain_vision/joint_rmse_deg"], rel=1e-3)


def test_trainer_test_takes_the_ers_subspace_from_the_training_sequences(tmp_path):
    """ers.subspace {motor: {VS: 2}}: trainer.test builds the state subspace and changes only ERS on proprioception."""
    dm = tiny_test_datamodule(tmp_path)
    settings = {"test_steps": 10, "window": 5, "iterations": 3}  # V_S reaches the joints three steps on
    plain = tiny_test_metrics(dm, **settings)
    sub = tiny_test_metrics(dm, **settings, subspace={"motor": {"VS": 2}}, subspace_scale=2.0)
    for m in ("vision_mse", "joint_rmse_deg"):
        assert sub[f"test/ers_vision/{m}"] == pytest.approx(plain[f"test/ers_vision/{m}"], rel=1e-5)
        assert sub[f"test/entrain_motor/{m}"] == plain[f"test/entrain_motor/{m}"]
    assert sub["test/ers_motor/vision_mse"] != pytest.approx(plain["test/ers_motor/vision_mse"], rel=1e-6)


def test_trainer_test_takes_the_proposals_repertoire_from_the_training_sequences(tmp_path):
    """ers.proposals {motor: true}: trainer.test keeps the training runs and changes only ERS on proprioception."""
    dm = tiny_test_datamodule(tmp_path)
    settings = {"test_steps": 12, "window": 3, "iterations": 3}
    plain = tiny_test_metrics(dm, **settings)
    jumping = tiny_test_metrics(dm, **settings, proposals={"motor": True})
    for m in ("vision_mse", "joint_rmse_deg"):
        assert jumping[f"test/ers_vision/{m}"] == pytest.approx(plain[f"test/ers_vision/{m}"], rel=1e-5)
    assert jumping["test/ers_motor/vision_mse"] != pytest.approx(plain["test/ers_motor/vision_mse"], rel=1e-6)


def test_ers_settings_can_be_given_as_a_mapping_and_are_checked():
    assert make_module(ers={"window": 3, "iterations": 2}).ers_config.window == 3
    with pytest.raises(ValueError, match="ers.window"):
        make_module(ers={"window": 0})
    with pytest.raises(TypeError, match="model.ers"):
        make_module(ers=[10, 10])


def test_a_swap_and_a_reset_combine_on_disjoint_sequences_and_pathways():
    """aid_pathways {pathway_swap: proprioceptive, pathway_reset: visual}: P swapped or V reset, never both."""
    aids = {"pathway_swap": "proprioceptive", "pathway_reset": "visual"}
    module, batch = make_module(pathway_swap=0.5, pathway_reset=0.5, aid_pathways=aids), tiny_batch(n=40)
    net, (vision, motor), n = module.network, (batch["vision"], batch["motor"]), 40
    steps = vision.shape[1] - 1
    torch.manual_seed(5)
    out = module.closed_loop(batch, pathway_swap=0.5, pathway_reset=0.5)
    torch.manual_seed(5)  # the same draws, in the same order
    t_r = int(torch.randint(1, steps, ()))
    swapped = torch.rand(n) < 0.5  # p_swap + p_reset = 1: every other sequence has V reset
    source = module.random_partners(n, vision.device)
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
        ({"pathway_swap": 0.5, "fast_reset": 0.5}, "cannot be combined with model.fast_reset"),
        ({"aid_pathways": {"swap": "visual"}}, "unknown aids"),
        ({"aid_pathways": {"pathway_swap": "vision"}}, "model.aid_pathways.pathway_swap must be one of"),
    ],
)
def test_aid_combinations_are_checked(kwargs, match):
    with pytest.raises(ValueError, match=match):
        make_module(**kwargs)


def test_aid_pathways_per_aid():
    module = make_module(aid_pathways={"pathway_swap": "proprioceptive"})
    assert module.pathways_for("pathway_swap") == "proprioceptive"
    assert module.pathways_for("intention_dropout") == "both"
    assert make_module(aid_pathways="visual").pathways_for("sequence_chain") == "visual"

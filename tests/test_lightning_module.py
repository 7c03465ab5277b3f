"""PVMDNNModule: the loss, the optimiser's lr_scales groups, the checks of its own keys, and trainer.test."""

from __future__ import annotations

from functools import partial

import pytest
import torch
from conftest import TINY_IMAGE, TINY_PROPRIO, TINY_VISUAL, smooth_sequences

from pvmdnn.lightning_module import PVMDNNModule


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


@pytest.mark.parametrize("layers", [["VS", "QQ"], {"touch": ["VS"]}, {"motor": []}])
def test_recognition_layers_are_checked(layers):
    with pytest.raises(ValueError, match="model.recognition_layers"):
        make_module(recognition_layers=layers)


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


def test_trainer_test_stops_within_one_ers_time_step_of_a_sigterm(tmp_path, monkeypatch):
    """Lightning's SIGTERM handler only sets ``trainer.received_sigterm``; the test batch's ERS checks it every
    time step and stops there (exit status 143), instead of after the whole batch."""
    import lightning as L
    from lightning.pytorch.utilities.exceptions import SIGTERMException

    from pvmdnn.ers import ErrorRegression

    steps = []
    advance = ErrorRegression.advance

    def counted(self, c, t, *args, **kwargs):
        steps.append(t)
        return advance(self, c, t, *args, **kwargs)

    monkeypatch.setattr(ErrorRegression, "advance", counted)

    class Sigterm(L.Callback):  # what the signal handler does, at the test batch's start
        def on_test_batch_start(self, trainer, *args) -> None:
            trainer._signal_connector.received_sigterm = True

    module = make_module(ers={"window": 2, "iterations": 1}, test_steps=8)
    trainer = L.Trainer(
        inference_mode=False,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        accelerator="cpu",
        callbacks=[Sigterm()],
    )
    with pytest.raises(SIGTERMException) as info:
        trainer.test(module, datamodule=tiny_test_datamodule(tmp_path), verbose=False)
    assert info.value.code == 143
    assert steps == [0]  # the first ERS time step finished, then it stopped (8 without the signal)

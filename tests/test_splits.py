"""The three splits: training primitives, the ERS validation draw, the test draws; who reads which."""

from __future__ import annotations

import dataclasses
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import lightning as L  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402
from conftest import TINY_IMAGE, TINY_PROPRIO, TINY_VISUAL, smooth_sequences  # noqa: E402

from callbacks import ERSEvaluation  # noqa: E402
from datamodules import PrimitivesDataModule, SequenceDataModule  # noqa: E402
from datamodules.sequence_datamodule import draws_of  # noqa: E402
from datamodules.sequences import load_sequences, save_sequences  # noqa: E402
from datamodules.simulation.primitives import PrimitiveConfig  # noqa: E402
from pvmdnn import scoring  # noqa: E402
from pvmdnn.ers import ERSConfig  # noqa: E402
from pvmdnn.lightning_module import PVMDNNModule  # noqa: E402

KW = dict(
    length=12,
    cycles=1.5,
    onset=1,
    rest=3,
    ramp=2,
    delay=3,
    control_dt=0.1,
    primitives=["L-full-none", "R-half-full", "B-full-half"],
    num_test_sequences=2,
    test_segments=3,
    image_height=16,
    image_width=20,
    isolate_renderer=False,
)


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    dm = PrimitivesDataModule(data_dir=str(tmp_path_factory.mktemp("splits")), **KW)
    dm.prepare_data()
    return dm


def test_validation_and_test_draws_never_overlap(simulated):
    dm = simulated
    val, test = dm.val_ers_data, dm.test_data
    assert draws_of(val).tolist() == [0, 0]  # val_seed 0
    assert draws_of(test).tolist() == [1, 1, 2, 2, 3, 3]  # test_seeds [1, 2, 3], two sequences each
    assert test.idxd.tolist() == list(range(6))
    sequences = [(f"val{i}", val, i) for i in range(2)] + [(f"test{i}", test, i) for i in range(6)]
    for a, (name_a, da, i) in enumerate(sequences):
        for name_b, db, j in sequences[:a]:
            assert not np.array_equal(da.joints[i], db.joints[j]), (name_a, name_b)
            assert not np.array_equal(da.vision[i], db.vision[j]), (name_a, name_b)
    # every split is made of the same training primitives: the labels index the training file
    for data in (val, test):
        assert set(np.unique(data.labels)) == {0, 1, 2}
    assert dm.val_ers_path != dm.test_path and dm.val_path == dm.train_path


def test_the_training_file_does_not_depend_on_the_seeds(simulated, tmp_path):
    other = PrimitivesDataModule(data_dir=str(tmp_path), **{**KW, "val_seed": 7, "test_seeds": [8]})
    other.prepare_data()
    assert other.cache_dir != simulated.cache_dir  # another cache, the same training data
    a, b = np.load(simulated.cache_files["train"]), np.load(other.cache_files["train"])
    assert sorted(a.files) == sorted(b.files)
    for key in a.files:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    assert draws_of(other.val_ers_data).tolist() == [7, 7] and draws_of(other.test_data).tolist() == [8, 8]
    # a draw is a function of its seed only: seed 1's sequences are the same whatever the other test draws
    ones = PrimitivesDataModule(data_dir=str(tmp_path), **{**KW, "test_seeds": [1]})
    for key in ("vision", "joints", "labels"):
        np.testing.assert_array_equal(ones.split_batch("test")[key], simulated.split_batch("test", draw=1)[key])


def test_several_validation_draws_are_the_draws_of_their_seeds(simulated, tmp_path):
    """val_seed: [0, 4] is the draw of seed 0 (the default validation) followed by the draw of seed 4."""
    two = PrimitivesDataModule(data_dir=str(tmp_path), **{**KW, "val_seed": [0, 4]})
    two.prepare_data()
    assert draws_of(two.val_ers_data).tolist() == [0, 0, 4, 4]
    assert two.val_ers_data.idxd.tolist() == [0, 1, 2, 3]
    for key in ("vision", "joints", "labels"):
        np.testing.assert_array_equal(two.split_batch("val", draw=0)[key], simulated.split_batch("val")[key])
    assert not np.array_equal(two.split_batch("val", draw=4)["joints"], two.split_batch("val", draw=0)["joints"])
    # the test split is the same three draws as with one validation draw
    np.testing.assert_array_equal(two.split_batch("test")["joints"], simulated.split_batch("test")["joints"])
    assert PrimitiveConfig(val_seed=0).cache_key() == PrimitiveConfig().cache_key()
    assert PrimitiveConfig(val_seed=[0, 4]).cache_key() != PrimitiveConfig().cache_key()
    assert PrimitiveConfig(val_seed=[]).val_seeds == [] and PrimitiveConfig(val_seed=None).val_seeds == []


def test_a_corrupt_validation_file_is_regenerated(simulated, tmp_path):
    dm = PrimitivesDataModule(data_dir=str(tmp_path), **KW)
    dm.prepare_data()
    path = dm.cache_files["val_ers"]
    path.write_bytes(path.read_bytes()[:100])
    assert "val_ers.npz" in dm.cache_problem()
    fresh = PrimitivesDataModule(data_dir=str(tmp_path), **KW)
    fresh.prepare_data()
    assert fresh.simulated and fresh.cache_problem() is None
    np.testing.assert_array_equal(load_sequences(path).joints, simulated.val_ers_data.joints)


@pytest.mark.parametrize(
    ("settings", "match"),
    [
        ({"val_seed": 1, "test_seeds": [1, 2]}, "contains val_seed"),
        ({"test_seeds": [2, 2]}, "duplicates"),
        ({"test_seeds": [-1]}, ">= 0"),
        ({"val_seed": [0, 5], "test_seeds": [1, 5]}, r"contains val_seed \[5\]"),
        ({"val_seed": [0, 0]}, "val_seed contains duplicates"),
        ({"val_seed": [0, -2]}, ">= 0"),
    ],
)
def test_seed_settings_are_checked(settings, match):
    with pytest.raises(ValueError, match=match):
        PrimitiveConfig(**settings)


def test_no_seed_no_file(tmp_path):
    dm = PrimitivesDataModule(data_dir=str(tmp_path), **{**KW, "primitives": ["B-half-half"], "val_seed": None})
    assert set(dm.cache_files) == {"train", "test"}
    _ = dm.train_data
    assert dm.val_ers_path is None
    with pytest.raises(ValueError, match="val_ers_path"):
        dm.val_ers_dataloader()


# ---------------------------------------------------------------------- who reads which split
def _module(**kw) -> PVMDNNModule:
    torch.manual_seed(0)
    module = PVMDNNModule(TINY_IMAGE, 2, 10, 3, visual=TINY_VISUAL, proprio=TINY_PROPRIO, test_steps=6, **kw)
    with torch.no_grad():
        for p in module.network.initial_states.values():
            p.normal_(0, 1.0)
    return module


def _sequence_files(tmp_path) -> SequenceDataModule:
    """Three training sequences; an ERS validation file and a test file of other concatenations of them."""
    vision, motor, joints = smooth_sequences(3, 5, TINY_IMAGE)

    def joined(order: list[int], draw: int) -> dict[str, np.ndarray]:
        pick = lambda a: np.concatenate([a[order[0], :1]] + [a[p, 1:] for p in order])[None]  # noqa: E731
        labels = np.array([[order[0]] + [p for p in order for _ in range(4)]])
        return {"vision": pick(vision), "motor": pick(motor), "joints": pick(joints), "labels": labels, "draw": [draw]}

    def save(name: str, parts: list[dict]) -> str:
        arrays = {k: np.concatenate([np.asarray(p[k]) for p in parts]) for k in parts[0]}
        return str(save_sequences(tmp_path / name, **arrays))

    train = save_sequences(tmp_path / "train.npz", vision=vision, motor=motor, joints=joints)
    val = save("val.npz", [joined([2, 0], 0)])
    test = save("test.npz", [joined([0, 1], 1), joined([1, 2], 2)])
    return SequenceDataModule(train_path=str(train), val_ers_path=val, test_path=test)


def test_trainer_test_scores_the_test_split_only(tmp_path):
    dm = _sequence_files(tmp_path)
    module = _module(ers={"window": 2, "iterations": 2})
    net, config, layers = module.network, module.ers_config, module.recognition_layers
    refs = scoring.ers_references(net, dm.training_batch(), dm.sequence_info["gesture"], config, layers)
    settings = (config, module.test_conditions, module.test_steps, *refs)
    own = scoring.ers_scores(net, module.codec, dm.split_batch("test"), *settings)
    on_val = scoring.ers_scores(net, module.codec, dm.split_batch("val"), *settings)
    os.remove(dm.val_ers_path)  # trainer.test never reads the validation file
    trainer = L.Trainer(
        inference_mode=False, logger=False, enable_checkpointing=False, enable_progress_bar=False, accelerator="cpu"
    )
    trainer.test(module, datamodule=dm, verbose=False)
    logged = {k: float(v) for k, v in trainer.callback_metrics.items()}
    for condition, metrics in own.items():
        for name in ("vision_mse", "joint_rmse_deg"):
            assert logged[f"test/{condition}/{name}"] == pytest.approx(metrics[name], rel=1e-5), (condition, name)
    assert logged["test/ers_vision/vision_mse"] != pytest.approx(on_val["ers_vision"]["vision_mse"], rel=1e-3)


def test_the_validation_file_must_not_be_the_test_file(tmp_path):
    dm = _sequence_files(tmp_path)
    dm.val_ers_path = dm.test_path
    with pytest.raises(ValueError, match="must not be the test sequences"):
        dm.val_ers_dataloader()


def test_ers_evaluation_runs_the_models_own_ers_on_the_validation_split(tmp_path):
    """The callback's val/ers/... equal ers_scores of the model's ERS config (with the callback's window and
    iterations) and recognition layers on the validation sequences; a plain config gives other scores."""
    dm = _sequence_files(tmp_path)
    ers = {
        "window": 3,
        "iterations": 2,
        "layers": {"motor": ["VS", "PF", "PM", "PS"]},
        "subspace": {"motor": {"VS": 2}},
        "start_intentions": {"motor": True},
    }
    module = _module(ers=ers, recognition_layers={"vision": ["VS", "PS"], "motor": ["PF", "PM", "PS"]})
    callback = ERSEvaluation(every_n_epochs=1, num_sequences=1, steps=6, window=2, iterations=3)
    trainer = L.Trainer(
        max_epochs=1, inference_mode=False, logger=False, enable_checkpointing=False, enable_progress_bar=False,
        accelerator="cpu", callbacks=[callback], num_sanity_val_steps=0, enable_model_summary=False,
    )  # fmt: skip
    trainer.fit(module, datamodule=dm)
    logged = {k: float(v) for k, v in trainer.callback_metrics.items() if k.startswith("val/ers/")}
    assert logged
    config = callback.config_for(module)
    assert (config.window, config.iterations) == (2, 3)
    assert config.extensions == module.ers_config.extensions
    module.eval()
    val, train = dm.split_batch("val"), dm.training_batch()
    net, layers, conditions = module.network, module.recognition_layers, module.test_conditions

    def scores(config: ERSConfig) -> dict[str, dict[str, float]]:
        refs = scoring.ers_references(net, train, dm.sequence_info["gesture"], config, layers)
        return scoring.ers_scores(net, module.codec, val, config, conditions, 6, *refs)

    own, plain = scores(config), scores(ERSConfig(window=2, iterations=3))
    for condition, metrics in own.items():
        for name, value in metrics.items():
            assert logged[f"val/ers/{condition}/{name}"] == pytest.approx(value, rel=1e-5, nan_ok=True)
    assert logged["val/ers/ers_motor/vision_mse"] != pytest.approx(plain["ers_motor"]["vision_mse"], rel=1e-4)


def test_ers_evaluation_needs_the_validation_split(tmp_path):
    dm = _sequence_files(tmp_path)
    dm.val_ers_path = None
    module = _module(ers={"window": 2, "iterations": 1})
    trainer = L.Trainer(
        max_epochs=1, inference_mode=False, logger=False, enable_checkpointing=False, enable_progress_bar=False,
        accelerator="cpu", callbacks=[ERSEvaluation(steps=4)], num_sanity_val_steps=0, enable_model_summary=False,
    )  # fmt: skip
    with pytest.raises(ValueError, match="data.val_ers_path is not set"):
        trainer.fit(module, datamodule=dm)


def test_ers_evaluation_overrides_only_what_it_is_given():
    module = _module(ers={"window": 5, "iterations": 4, "lr": 0.05, "start_intentions": True})
    assert ERSEvaluation().config_for(module) == module.ers_config
    cheap = ERSEvaluation(window=2).config_for(module)
    assert cheap == dataclasses.replace(module.ers_config, window=2)

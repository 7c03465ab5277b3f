"""The Python API of the README: a DataModule, a module sized by it, trainer.fit and trainer.test."""

from __future__ import annotations

import lightning as L
import pytest
import yaml
from conftest import ROOT

from datamodules import PrimitivesDataModule
from pvmdnn.lightning_module import PVMDNNModule


def tiny_datamodule(data_dir) -> PrimitivesDataModule:
    """The data of configs/tiny.yaml, built from Python."""
    config = yaml.safe_load((ROOT / "configs" / "tiny.yaml").read_text())
    return PrimitivesDataModule(**{**config["data"]["init_args"], "data_dir": str(data_dir)})


def test_from_datamodule_takes_the_sizes_the_cli_links(tiny_data_dir):
    dm = tiny_datamodule(tiny_data_dir)
    model = PVMDNNModule.from_datamodule(dm, visual={"channels": [2, 3, 4]}, proprio={"units": [8, 6, 4]})
    assert model.network.image_size == dm.image_size == (24, 32)
    assert (model.network.num_joints, model.network.softmax_units) == (dm.num_joints, dm.softmax_units)
    assert model.network.num_sequences == dm.num_sequences == 4
    assert model.codec.width == dm.codec.width and model.codec.units == dm.softmax_units
    with pytest.raises(ValueError, match="come from the data"):
        PVMDNNModule.from_datamodule(dm, num_sequences=3)


def test_fit_then_test_from_python(tiny_data_dir, tmp_path):
    dm = tiny_datamodule(tiny_data_dir)
    model = PVMDNNModule.from_datamodule(
        dm,
        visual={"channels": [2, 3, 4]},
        proprio={"units": [8, 6, 4]},
        ers={"window": 4, "iterations": 2},
        test_steps=12,
        test_conditions=["ers_vision", "entrain_vision"],
    )
    trainer = L.Trainer(
        max_epochs=2, logger=False, enable_checkpointing=False, enable_progress_bar=False, default_root_dir=tmp_path
    )
    trainer.fit(model, datamodule=dm)
    (scores,) = trainer.test(model, datamodule=dm, verbose=False)
    for condition in ("ers_vision", "entrain_vision"):
        assert scores[f"test/{condition}/vision_mse"] >= 0
        assert scores[f"test/{condition}/joint_rmse_deg"] >= 0

"""scripts/experiment1.py: Experiment 1 and the initial-state silhouettes of a trained run."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from conftest import load_script, tiny_args

from pvmdnn.evaluation import generation_scores
from pvmdnn.lightning_module import PVMDNNModule


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, tiny_data_dir) -> Path:
    tmp = tmp_path_factory.mktemp("exp1")
    cli = load_script("fit").main(tiny_args(tmp, tiny_data_dir, "--test_after_fit", "false"))
    return Path(cli.trainer.logger.log_dir)


def test_experiment1_scores_the_checkpoints_generation(run_dir):
    out = load_script("experiment1").main(["--run", str(run_dir), "--ckpt", "last"])
    model = PVMDNNModule.load_from_checkpoint(out["checkpoint"], map_location="cpu")
    assert Path(out["checkpoint"]).name == "last.ckpt"
    dm = load_script("experiment1").datamodule_of(run_dir / "config.yaml")
    scores, _ = generation_scores(model.network, model.codec, dm.training_batch())
    assert out["vision_mse"] == pytest.approx(scores["vision_mse"])
    assert out["vision_ratio"] == pytest.approx(scores["vision_mse"] / scores["mean_frame_mse"])
    for layer in ("VS", "PS"):
        assert math.isnan(out[f"silhouette_{layer}"]) or -1.0 <= out[f"silhouette_{layer}"] <= 1.0


def test_a_folder_without_a_config_is_refused(tmp_path):
    with pytest.raises(FileNotFoundError, match="no config.yaml"):
        load_script("experiment1").main(["--run", str(tmp_path)])

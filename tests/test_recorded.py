"""configs/recorded.yaml end to end on data in the authors' layout: no joints, no labels, the release's width."""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from conftest import ROOT, TINY_IMAGE, load_script, smooth_sequences

from datamodules import load_sequences, save_sequences
from pvmdnn.codec import SoftmaxCodec
from pvmdnn.ers import ERSConfig

RELEASE_WIDTH = 7.07  # about the width of the authors' published codes


def authors_layout(tmp: Path, n: int = 2, length: int = 12, seed: int = 0) -> tuple[Path, np.ndarray]:
    """vision, motor (codes at the release's width, rounded as its text files are) and idxd only."""
    vision, _, joints = smooth_sequences(n, length, TINY_IMAGE, seed)
    motor = np.round(SoftmaxCodec(width=RELEASE_WIDTH).encode(joints).astype(np.float64), 6)
    path = tmp / f"release{seed}.npz"
    np.savez(path, vision=vision.astype(np.float64), motor=motor, idxd=np.arange(n, dtype=np.int32))
    return path, joints


TINY_MODEL = [
    "--model.init_args.visual",
    "{channels: [2, 2, 3], kernels: [3, 2, 3], strides: [1, 2, 1], tau: [2.0, 4.0, 8.0], recurrent_kernel: 2}",
    "--model.init_args.proprio",
    "{units: [5, 4, 3], tau: [2.0, 4.0, 8.0]}",
    "--model.init_args.ers",
    "{window: 3, iterations: 2, lr: 0.1}",
    "--trainer.max_epochs",
    "3",
    "--trainer.check_val_every_n_epoch",
    "1",
    "--trainer.accelerator",
    "cpu",
]


def test_recorded_config_is_standalone_with_the_papers_network_and_ers():
    cfg = yaml.safe_load((ROOT / "configs" / "recorded.yaml").read_text())
    paper = yaml.safe_load((ROOT / "configs" / "paper.yaml").read_text())
    model = cfg["model"]["init_args"]
    assert model["visual"] == paper["model"]["init_args"]["visual"]
    assert model["proprio"] == paper["model"]["init_args"]["proprio"]
    assert model["optimizer"] == paper["model"]["init_args"]["optimizer"]
    defaults = ERSConfig()  # the paper's W = 30, 50 iterations, lr 0.1
    assert model["ers"] == {"window": defaults.window, "iterations": defaults.iterations, "lr": defaults.lr}
    assert cfg["data"]["class_path"] == "datamodules.SequenceDataModule"
    assert {"train_path", "test_path", "codec_width"} <= set(cfg["data"]["init_args"])
    assert 1000 <= cfg["trainer"]["max_epochs"] <= 10000  # a few thousand Adam steps (one batch an epoch)
    assert "__base__" not in cfg and not any(k.startswith("extends") for k in cfg)


@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("recorded")
    train, joints = authors_layout(tmp)
    test, test_joints = authors_layout(tmp, n=1, length=10, seed=1)  # unlabelled, like the release's
    handler = _Collect()
    logging.getLogger("lightning.pytorch").addHandler(handler)
    try:
        args = ["--config", str(ROOT / "configs" / "recorded.yaml"), *TINY_MODEL]
        args += ["--data.init_args.train_path", str(train), "--data.init_args.test_path", str(test)]
        args += ["--trainer.logger.init_args.save_dir", str(tmp / "runs")]
        cli = load_script("fit").main(args)
    finally:
        logging.getLogger("lightning.pytorch").removeHandler(handler)
    return cli, handler.lines, joints, test_joints


class _Collect(logging.Handler):
    def __init__(self) -> None:
        super().__init__()
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(record.getMessage())


def test_fitted_codec_reaches_model_checkpoint_and_saved_config(recorded_run):
    cli, lines, joints, _ = recorded_run
    width = cli.datamodule.codec.width
    assert width == pytest.approx(RELEASE_WIDTH, rel=0.01) and cli.datamodule.codec_source == "fit"
    assert any("fitted width" in line and "log-residual" in line for line in lines)
    assert cli.model.codec.width == width
    log_dir = Path(cli.trainer.logger.log_dir)
    ckpt = torch.load(log_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    assert ckpt["hyper_parameters"]["codec"]["width"] == width
    saved = yaml.safe_load((log_dir / "config.yaml").read_text())
    assert saved["data"]["init_args"]["codec_width"] == width  # the saved config rebuilds it without a fit
    # the decoded training joints are the truth to a tenth of a degree
    np.testing.assert_allclose(cli.datamodule.training_batch()["joints"].numpy(), joints, atol=0.1)


def test_unlabelled_test_file_scores_vision_and_joints_only(recorded_run):
    cli, lines, _, _ = recorded_run
    metrics = {k: float(v) for k, v in cli.trainer.callback_metrics.items() if k.startswith("test/")}
    for condition in ("ers_vision", "ers_motor", "entrain_vision", "entrain_motor"):
        for name in ("vision_mse", "joint_rmse_deg"):
            assert math.isfinite(metrics[f"test/{condition}/{name}"]), (condition, name)
    assert not [k for k in metrics if "recognition" in k or "gesture" in k or "replay" in k], sorted(metrics)
    assert all(math.isfinite(v) for v in metrics.values())
    assert sum("recognition is not scored" in line for line in lines) == 1


def test_pca_with_two_sequences_logs_explained_variance_and_no_silhouette(recorded_run):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    cli, lines, _, _ = recorded_run
    acc = EventAccumulator(cli.trainer.logger.log_dir, size_guidance={"scalars": 0})
    acc.Reload()
    keys = acc.Tags()["scalars"]
    assert "val/pca/VS/explained_variance_pc1" in keys and "val/pca/PS/explained_variance_pc2" in keys
    assert not [k for k in keys if "silhouette" in k]
    values = [e.value for k in keys if k.startswith("val/") for e in acc.Scalars(k)]
    assert values and all(math.isfinite(v) for v in values)  # no NaN metric
    assert sum("no silhouette" in line for line in lines) == 1


def test_ers_sequences_from_a_training_file(tmp_path):
    make = load_script("make_ers_sequences")
    train, _ = authors_layout(tmp_path, n=2, length=9)
    paths = make.main(["--train", str(train), "--out", str(tmp_path / "ers"), "--seeds", "0", "1", "--segments", "3"])
    val, test = load_sequences(paths[0]), load_sequences(paths[1])
    assert val.vision.shape == (1, 1 + 3 * 8, *TINY_IMAGE) and val.codec.width == pytest.approx(RELEASE_WIDTH, 0.01)
    assert not np.array_equal(val.joints, test.joints)  # seeds differ
    again = make.main(["--train", str(train), "--out", str(tmp_path / "again"), "--seeds", "0", "--segments", "3"])
    np.testing.assert_array_equal(load_sequences(again[0]).vision, val.vision)  # seeded
    np.testing.assert_allclose(val.codec.decode(val.motor), val.joints, atol=1e-3)  # motor encodes the joints
    noise = val.joints - val.extra["joints_clean"]
    assert 1.0 < noise.std() < 3.0  # 2 degrees of joint noise
    src = load_sequences(train)
    seg = val.extra["segments"][0]
    assert set(val.labels[0].tolist()) <= {0, 1} and val.labels[0, 1] == seg[0] and val.labels[0, -1] == seg[-1]
    np.testing.assert_allclose(val.vision[0, 0], src.vision[seg[0], 0], atol=1e-6)  # starts at the home frame
    apart = load_sequences(
        make.main(["--train", str(train), "--out", str(tmp_path / "a"), "--seeds", "0", "--apart"])[0]
    )
    assert apart.labels is None
    clean = apart.extra["joints_clean"][0]
    assert np.abs(clean[:, 0] - clean[:, 1]).max() > 5.0  # the two joints move apart


def test_written_sequences_round_trip_their_codec(tmp_path):
    codec = SoftmaxCodec(0, 120, 10, RELEASE_WIDTH)
    vision, _, joints = smooth_sequences(2, 5, TINY_IMAGE)
    path = save_sequences(tmp_path / "x.npz", codec=codec, vision=vision, motor=codec.encode(joints))
    assert load_sequences(path).codec.kwargs == codec.kwargs


def test_ers_draws_with_the_runs_ers_scores_as_trainer_test(recorded_run, tmp_path):
    """scripts/ers_draws.py --ers run: the run's ERS (extensions, recognition layers) as trainer.test scores it."""
    cli = recorded_run[0]
    log_dir = Path(cli.trainer.logger.log_dir)
    test, _ = authors_layout(tmp_path, n=1, length=10, seed=1)
    ers = "{window: 3, iterations: 2, lr: 0.1, extensions: {motor: {layers: [PF, PM, PS], subspace: {PS: 2}}}}"
    run = ["--config", str(log_dir / "config.yaml"), "--ckpt_path", str(log_dir / "checkpoints" / "last.ckpt")]
    run += ["--model.init_args.ers", ers, "--trainer.logger", "false"]
    tested = load_script("test").main([*run, "--data.init_args.test_path", str(test)])
    draws = load_script("ers_draws")
    own = draws.main(["--tests", str(test), "--ers", "run", *run])["per_file"][str(test)]
    paper = draws.main(["--tests", str(test), "--window", "3", "--iterations", "2", *run])["per_file"][str(test)]
    for condition in ("ers_vision", "ers_motor", "entrain_vision", "entrain_motor"):
        for metric in ("vision_mse", "joint_rmse_deg"):
            expected = float(tested[f"test/{condition}/{metric}"])
            assert own[condition][metric] == pytest.approx(expected, rel=1e-5), (condition, metric)
    assert own["ers_motor"]["vision_mse"] != pytest.approx(paper["ers_motor"]["vision_mse"], rel=1e-3)
    assert own["ers_vision"]["vision_mse"] == pytest.approx(paper["ers_vision"]["vision_mse"], rel=1e-5)
    with pytest.raises(SystemExit, match="--layers"):
        draws.main(["--tests", str(test), "--ers", "run", "--layers", "{motor: [PF]}", *run])

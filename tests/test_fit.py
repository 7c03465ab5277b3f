"""Integration: scripts/fit.py in-process on configs/tiny.yaml, real TensorBoard files, checkpoint reload."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch
from conftest import ROOT
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from pvmdnn.lightning_module import PVMDNNModule


def load_fit_script():
    spec = importlib.util.spec_from_file_location("fit_script", ROOT / "scripts" / "fit.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def events(log_dir) -> EventAccumulator:
    files = sorted(log_dir.glob("events.out.tfevents.*"))
    assert files, f"no TensorBoard event file in {log_dir}"
    acc = EventAccumulator(str(log_dir), size_guidance={"scalars": 0, "images": 0})
    acc.Reload()
    return acc


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fit")
    args = ["--config", str(ROOT / "configs" / "tiny.yaml"), "--trainer.logger.init_args.save_dir",
            str(tmp / "runs"), "--trainer.max_epochs", "40", *tiny_data_args(tmp)]
    cli = load_fit_script().main(args)
    return cli, tmp


def tiny_data_args(tmp):
    from conftest import smooth_sequences

    from datamodules import save_sequences

    vision, motor, joints = smooth_sequences(3, 12, (24, 32))
    path = save_sequences(tmp / "train.npz", vision=vision, motor=motor, joints=joints)
    return ["--data.init_args.train_path", str(path)]


def test_loss_falls_and_tags_are_in_the_event_file(tiny_run):
    cli, _ = tiny_run
    acc = events(Path(cli.trainer.logger.log_dir))
    tags = acc.Tags()
    for tag in ("train/loss", "train/E_V", "train/E_P", "val/loss"):
        assert tag in tags["scalars"], tag
    assert "train/frames_target_vs_predicted" in tags["images"]
    assert "train/joints_target_vs_predicted" in tags["images"]  # add_figure writes an image
    loss = [e.value for e in acc.Scalars("train/loss")]
    assert len(loss) >= 40
    assert sum(loss[-5:]) / 5 < 0.6 * sum(loss[:3]) / 3, loss
    e_v, e_p = acc.Scalars("train/E_V")[-1].value, acc.Scalars("train/E_P")[-1].value
    assert abs(e_v + e_p - loss[-1]) < 1e-3 * max(1.0, loss[-1])


def test_checkpoints_reload_to_identical_outputs(tiny_run):
    cli, _ = tiny_run
    ckpt_dir = Path(cli.trainer.logger.log_dir) / "checkpoints"
    assert (ckpt_dir / "last.ckpt").is_file()
    assert list(ckpt_dir.glob("best-*.ckpt"))
    reloaded = PVMDNNModule.load_from_checkpoint(ckpt_dir / "last.ckpt")
    batch = next(iter(cli.datamodule.train_dataloader()))
    model = cli.model.eval()
    with torch.no_grad():
        a = model.closed_loop(batch)
        b = reloaded.eval().closed_loop(batch)
    assert torch.equal(a.vision, b.vision) and torch.equal(a.motor, b.motor)


def test_saved_config_is_reusable(tiny_run):
    cli, tmp = tiny_run
    saved = Path(cli.trainer.logger.log_dir) / "config.yaml"
    assert saved.is_file()
    again = load_fit_script().main(["--config", str(saved), "--trainer.max_epochs", "1"])
    assert again.trainer.current_epoch == 1
    assert again.trainer.logger.log_dir != cli.trainer.logger.log_dir  # a new version, nothing overwritten

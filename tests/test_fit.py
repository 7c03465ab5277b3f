"""Integration: scripts/fit.py in-process on configs/tiny.yaml, real TensorBoard files, checkpoint reload."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from conftest import load_script, tiny_args
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from pvmdnn.evaluation import CONDITIONS, METRICS
from pvmdnn.lightning_module import PVMDNNModule


def events(log_dir) -> EventAccumulator:
    files = sorted(log_dir.glob("events.out.tfevents.*"))
    assert files, f"no TensorBoard event file in {log_dir}"
    acc = EventAccumulator(str(log_dir), size_guidance={"scalars": 0, "images": 0})
    acc.Reload()
    return acc


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory, tiny_data_dir):
    tmp = tmp_path_factory.mktemp("fit")
    # two batches of two primitives an epoch, so that an epoch's mean loss differs from its last batch's
    args = tiny_args(tmp, tiny_data_dir, "--trainer.max_epochs", "40", "--data.init_args.batch_size", "2")
    cli = load_script("fit").main(args)
    return cli, tmp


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
    # the YAML's cosine lr schedule is used: 0.01 at the start, near its floor 0.001 after 40 epochs
    lr = [e.value for e in acc.Scalars("lr-Adam")]
    assert lr[0] == pytest.approx(0.01) and lr[-1] < 0.0015 and all(a >= b for a, b in zip(lr, lr[1:])), lr
    # teacher forcing β: 0.5 at epoch 0, falling linearly, pure closed loop from epoch 20 on
    beta = [(e.step, e.value) for e in acc.Scalars("train/teacher_forcing")]
    per_epoch = len(loss) // 40
    assert beta[0][1] == pytest.approx(0.5)
    assert beta[10 * per_epoch][1] == pytest.approx(0.25)
    assert all(b == 0.0 for _, b in beta[20 * per_epoch :]) and len(beta) == len(loss)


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


def test_last_checkpoint_is_the_final_epoch_and_best_the_lowest_closed_loop_loss(tiny_run):
    cli, _ = tiny_run
    ckpt_dir = Path(cli.trainer.logger.log_dir) / "checkpoints"
    assert sorted(p.name for p in ckpt_dir.iterdir() if not p.name.startswith("best-")) == ["last.ckpt"]
    last = torch.load(ckpt_dir / "last.ckpt", map_location="cpu", weights_only=False)
    assert last["epoch"] == 39  # 0-based: saved after the final epoch, whether or not its loss was the best
    (best_path,) = ckpt_dir.glob("best-*.ckpt")
    best_epoch = int(best_path.stem.removeprefix("best-epoch="))
    # train/loss is logged per step; the checkpoint monitors train/epoch_loss, its mean over the epoch's steps
    acc = events(Path(cli.trainer.logger.log_dir))
    loss = [e.value for e in acc.Scalars("train/loss")]
    per_epoch = len(loss) // 40
    assert per_epoch > 1, "tiny.yaml should have several batches an epoch, or the mean is the last batch"
    epoch_mean = [sum(loss[i * per_epoch : (i + 1) * per_epoch]) / per_epoch for i in range(40)]
    logged = [e.value for e in acc.Scalars("train/epoch_loss")]
    assert logged == pytest.approx(epoch_mean, rel=1e-5)  # equal batches: the weighted mean is the plain one
    epoch_end_loss = epoch_mean
    # only the closed-loop epochs are ranked (ClosedLoopCheckpoint): β > 0 before epoch 20 in tiny.yaml
    first_closed = cli.model.aids.teacher_forcing.epochs
    assert first_closed == 20
    closed = range(first_closed, 40)
    assert best_epoch == min(closed, key=epoch_end_loss.__getitem__), (best_epoch, epoch_end_loss)


def test_saved_config_is_reusable(tiny_run):
    cli, tmp = tiny_run
    saved = Path(cli.trainer.logger.log_dir) / "config.yaml"
    assert saved.is_file()
    again = load_script("fit").main(["--config", str(saved), "--trainer.max_epochs", "1"])
    assert again.trainer.current_epoch == 1
    assert again.trainer.logger.log_dir != cli.trainer.logger.log_dir  # a new version, nothing overwritten


def test_callbacks_and_trainer_test_log_their_tags(tiny_run):
    cli, _ = tiny_run
    acc = events(Path(cli.trainer.logger.log_dir))
    scalars = set(acc.Tags()["scalars"])
    expected = {f"val/gen/{m}" for m in ("vision_mse", "joint_rmse_deg", "mean_frame_mse")}
    for layer in ("VS", "PS"):
        expected |= {f"val/pca/{layer}/{m}" for m in ("explained_variance_pc1", "explained_variance_pc2", "silhouette")}
    for condition in CONDITIONS:
        for metric in METRICS:
            expected |= {f"val/ers/{condition}/{metric}", f"test/{condition}/{metric}"}
    expected |= {f"test/{p}/{m}" for p in ("replay", "primitive_mean") for m in ("vision_mse", "joint_rmse_deg")}
    assert expected <= scalars, sorted(expected - scalars)
    images = set(acc.Tags()["images"])
    assert {"val/gen/frames", "val/gen/joints", "val/pca/VS", "val/pca/PS"} <= images
    for condition in CONDITIONS:  # trainer.test's returned metrics are finite numbers
        for metric in ("vision_mse", "joint_rmse_deg", "recognition_acc"):
            value = float(cli.trainer.callback_metrics[f"test/{condition}/{metric}"])
            assert value == value and value >= 0, (condition, metric, value)

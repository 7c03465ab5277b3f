"""Two CPU processes (DDP over gloo): fit with the callbacks, then trainer.test with ERS, no deadlock."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from conftest import ROOT, load_script, tiny_args
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from pvmdnn.evaluation import CONDITIONS, METRICS


def two_process_fit(tmp_path, args: list[str]) -> subprocess.CompletedProcess:
    """Run scripts/fit.py with ``args`` (two DDP processes over gloo) in ``tmp_path``; it must exit 0."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "fit.py"), *args],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc


def test_two_process_ddp_fit_validate_and_test(tmp_path, tiny_data_dir):
    args = tiny_args(
        tmp_path,
        tiny_data_dir,
        "--trainer.strategy",
        "ddp",
        "--trainer.devices",
        "2",
        "--trainer.max_epochs",
        "4",
        "--trainer.check_val_every_n_epoch",
        "2",
        "--model.init_args.ers.extensions",
        "{motor: {subspace: {VS: 2}}}",  # each rank builds the state subspace from the training sequences
    )
    two_process_fit(tmp_path, args)
    runs = sorted((tmp_path / "runs" / "tiny").glob("version_*"))
    assert len(runs) == 1, runs  # rank 0 alone logs
    acc = EventAccumulator(str(runs[0]))
    acc.Reload()
    scalars = set(acc.Tags()["scalars"])
    expected = {f"test/{c}/{m}" for c in CONDITIONS for m in METRICS}
    expected |= {f"val/ers/{c}/{m}" for c in CONDITIONS for m in METRICS}
    expected |= {"val/gen/vision_mse", "val/pca/VS/silhouette", "train/loss"}
    assert expected <= scalars, sorted(expected - scalars)
    assert (runs[0] / "checkpoints" / "last.ckpt").is_file()


def logged_test_scores(run_dir) -> dict[str, float]:
    """The ``test/...`` scalars of the one TensorBoard run under ``run_dir`` (written by rank 0)."""
    runs = sorted(run_dir.glob("version_*"))
    assert len(runs) == 1, runs
    acc = EventAccumulator(str(runs[0]), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: acc.Scalars(tag)[-1].value for tag in acc.Tags()["scalars"] if tag.startswith("test/")}


def test_trainer_test_on_two_processes_scores_like_one_process(tmp_path, tiny_data_dir):
    """trainer.test over 2 DDP processes on an odd number of test sequences (the sampler repeats one to fill
    the 2nd share): every score equals the one-process score of the same checkpoint, to float rounding."""
    data = ["--data.init_args.num_test_sequences", "3", "--model.init_args.ers", "{window: 4, iterations: 4}"]
    fit = tiny_args(tmp_path, tiny_data_dir, "--trainer.max_epochs", "1", "--test_after_fit", "false", *data)
    cli = load_script("fit").main(fit)
    assert len(cli.datamodule.test_dataloader().dataset) % 2 == 1  # the 2 processes' shares are uneven
    ckpt = str(next((tmp_path / "runs" / "tiny").rglob("last.ckpt")))
    test = tiny_args(tmp_path, tiny_data_dir, *data, "--ckpt_path", ckpt)
    one = {k: float(v) for k, v in load_script("test").main(test).items()}  # one process, in this one
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    ddp = ["--trainer.devices", "2", "--trainer.strategy", "ddp", "--trainer.logger.init_args.name", "ddp"]
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "test.py"), *test, *ddp],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    two = logged_test_scores(tmp_path / "runs" / "ddp")
    expected = {f"test/{c}/{m}" for c in CONDITIONS for m in METRICS}
    expected |= {f"test/{c}/ers_iterations" for c in ("ers_vision", "ers_motor")}
    expected |= {f"test/{p}/{m}" for p in ("replay", "primitive_mean") for m in ("vision_mse", "joint_rmse_deg")}
    assert set(one) == set(two) == expected
    for tag, value in one.items():
        assert two[tag] == pytest.approx(value, rel=1e-5, abs=1e-7), tag

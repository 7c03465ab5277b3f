"""Two CPU processes (DDP over gloo): fit with the callbacks, then trainer.test with ERS, no deadlock."""

from __future__ import annotations

import os
import subprocess
import sys

from conftest import ROOT, tiny_args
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
        "--model.init_args.ers.subspace",
        "{motor: {VS: 2}}",  # each rank builds the state subspace from the training sequences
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

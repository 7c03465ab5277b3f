"""Reliability: kill and resume, atomic checkpoints, numerical faults, bad checkpoints and configs, determinism."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import lightning as L
import numpy as np
import pytest
import torch
from conftest import ROOT, tiny_args
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from datamodules import DataFileError, load_sequences
from pvmdnn.checkpointing import AtomicCheckpointIO
from pvmdnn.lightning_module import NonFiniteLossError

ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
FIT = str(ROOT / "scripts" / "fit.py")


def run_fit(cwd: Path, args: list[str], timeout: int = 300) -> subprocess.CompletedProcess:
    proc = subprocess.run(
        [sys.executable, FIT, *args], cwd=cwd, env=ENV, capture_output=True, text=True, timeout=timeout
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    return proc


def final_weights(run_dir: Path) -> dict[str, torch.Tensor]:
    return torch.load(run_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)["state_dict"]


def test_sigkill_mid_training_then_resume_matches_an_uninterrupted_run(tmp_path, tiny_data_dir):
    epochs = "60"
    common = ["--trainer.max_epochs", epochs, "--test_after_fit", "false"]
    # The uninterrupted reference run.
    ref = tmp_path / "ref"
    ref.mkdir()
    run_fit(ref, tiny_args(ref, tiny_data_dir, *common))
    # The same run, killed with SIGKILL once a few epochs are checkpointed.
    crash = tmp_path / "crash"
    crash.mkdir()
    proc = subprocess.Popen(
        [sys.executable, FIT, *tiny_args(crash, tiny_data_dir, *common)],
        cwd=crash,
        env=ENV,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    last = crash / "runs" / "tiny" / "version_0" / "checkpoints" / "last.ckpt"
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        if last.exists() and torch.load(last, weights_only=False)["epoch"] >= 3:
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the run finished before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    killed_at = torch.load(last, weights_only=False)["epoch"]
    assert killed_at < int(epochs) - 1
    # Resume from the newest last.ckpt of the same logger, in place.
    out = run_fit(crash, tiny_args(crash, tiny_data_dir, *common, "--ckpt_path", "last"))
    assert "Restored all states" in out.stdout + out.stderr
    assert not (crash / "runs" / "tiny" / "version_1").exists()
    a, b = final_weights(ref / "runs" / "tiny" / "version_0"), final_weights(crash / "runs" / "tiny" / "version_0")
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6, msg=k)


def test_a_kill_while_saving_never_breaks_the_last_good_checkpoint(tmp_path):
    target = tmp_path / "last.ckpt"
    writer = textwrap.dedent(f"""
        import sys, torch
        sys.path.insert(0, {str(ROOT)!r})
        from pvmdnn.checkpointing import AtomicCheckpointIO
        io = AtomicCheckpointIO()
        i = 0
        while True:
            i += 1
            io.save_checkpoint({{"i": i, "w": torch.full((4_000_000,), float(i))}}, {str(target)!r})
    """)
    for _ in range(3):
        proc = subprocess.Popen([sys.executable, "-c", writer], env=ENV)
        deadline = time.time() + 60
        while not target.exists() and time.time() < deadline:
            time.sleep(0.01)
        time.sleep(0.3 + np.random.default_rng().uniform(0, 0.4))  # lands inside some write
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        ckpt = AtomicCheckpointIO().load_checkpoint(target)
        assert float(ckpt["w"][0]) == ckpt["i"] and float(ckpt["w"][-1]) == ckpt["i"]


def test_a_failed_save_leaves_the_old_file_and_no_temporary(tmp_path):
    io = AtomicCheckpointIO()
    io.save_checkpoint({"ok": 1}, tmp_path / "a.ckpt")

    class Unpicklable:
        def __reduce__(self):
            raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        io.save_checkpoint({"bad": Unpicklable()}, tmp_path / "a.ckpt")
    assert io.load_checkpoint(tmp_path / "a.ckpt") == {"ok": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["a.ckpt"]


class PoisonWeights(L.Callback):
    """Turns one kernel into NaN at the start or the end of a given epoch (a fault from outside)."""

    def __init__(self, epoch: int, when: str) -> None:
        self.epoch, self.when = epoch, when

    def _poison(self, trainer, pl_module):
        if trainer.current_epoch == self.epoch:
            with torch.no_grad():
                pl_module.network.visual.k_in.fill_(float("nan"))

    def on_train_epoch_start(self, trainer, pl_module):
        if self.when == "start":
            self._poison(trainer, pl_module)

    def on_train_epoch_end(self, trainer, pl_module):
        if self.when == "end":  # runs before the checkpoint callbacks of this epoch
            self._poison(trainer, pl_module)


@pytest.mark.parametrize(
    ("when", "match"),
    [
        ("start", r"train: E_V became nan at epoch 5, global step 5"),
        ("end", r"refusing to save a checkpoint at epoch 5: non-finite values in \['network.visual.k_in'\]"),
    ],
)
def test_nan_stops_training_and_keeps_the_good_checkpoints(tmp_path, tiny_data_dir, when, match):
    cli_args = tiny_args(tmp_path, tiny_data_dir, "--trainer.max_epochs", "20", "--test_after_fit", "false")
    from pvmdnn.cli import PVMDNNCLI

    cli = PVMDNNCLI(args=cli_args)
    cli.trainer.callbacks.insert(0, PoisonWeights(epoch=5, when=when))
    with pytest.raises(NonFiniteLossError, match=match):
        cli.trainer.fit(cli.model, datamodule=cli.datamodule)
    ckpts = Path(cli.trainer.logger.log_dir) / "checkpoints"
    for path in [ckpts / "last.ckpt", *ckpts.glob("best-*.ckpt")]:
        state = torch.load(path, weights_only=False)
        assert state["epoch"] <= 4, path  # nothing from the broken epochs
        assert all(torch.isfinite(v).all() for v in state["state_dict"].values()), path


def test_a_checkpoint_of_other_sizes_is_refused_clearly(tmp_path, tiny_data_dir):
    run_fit(tmp_path, tiny_args(tmp_path, tiny_data_dir, "--trainer.max_epochs", "1", "--test_after_fit", "false"))
    ckpt = tmp_path / "runs" / "tiny" / "version_0" / "checkpoints" / "last.ckpt"
    from pvmdnn.cli import PVMDNNCLI

    cli = PVMDNNCLI(
        args=tiny_args(
            tmp_path,
            tiny_data_dir,
            "--model.init_args.visual.channels",
            "[3, 3, 4]",
            "--trainer.max_epochs",
            "3",
            "--test_after_fit",
            "false",
        )
    )
    with pytest.raises(ValueError, match=r"other sizes:\n  visual: checkpoint .*channels.*\[2, 3, 4\]"):
        cli.trainer.fit(cli.model, datamodule=cli.datamodule, ckpt_path=str(ckpt))
    assert torch.load(ckpt, weights_only=False)["epoch"] == 0  # the old checkpoint is untouched


@pytest.mark.parametrize(
    ("override", "match"),
    [
        (["--model.init_args.visual.tau", "[0.5, 4, 8]"], "time constants must be >= 1"),
        (["--model.init_args.ers.window", "0"], r"ers.window \(W\)"),
        (["--model.init_args.ers.iterations", "0"], "ers.iterations"),
        (["--model.init_args.ers.lr", "-0.1"], "ers.lr"),
        (["--model.init_args.ers.modality", "touch"], "modality"),
        (["--model.init_args.optimizer.init_args.lr", "-1"], "learning rate"),
        (["--data.init_args.softmax_units", "1"], "units"),
        (["--model.init_args.teacher_forcing", "1.5"], r"teacher_forcing must be in \[0, 1\]"),
        (["--model.init_args.teacher_forcing_epochs", "0"], "teacher_forcing_epochs"),
    ],
)
def test_bad_config_values_fail_before_training(tmp_path, tiny_data_dir, override, match, capsys):
    from pvmdnn.cli import PVMDNNCLI

    with pytest.raises((ValueError, SystemExit)) as err:
        cli = PVMDNNCLI(args=tiny_args(tmp_path, tiny_data_dir, *override))
        cli.trainer.fit(cli.model, datamodule=cli.datamodule)  # the optimizer is built at fit start
    text = str(err.value) + capsys.readouterr().err
    assert re.search(match, text), text[-2000:]
    assert not list(tmp_path.glob("runs/tiny/version_*/checkpoints/*.ckpt"))


# ------------------------------------------------------------------ property-based data validation
@st.composite
def corrupted_files(draw):
    n, length, h, w = draw(st.integers(1, 3)), draw(st.integers(2, 5)), draw(st.integers(1, 6)), draw(st.integers(1, 6))
    d, s = draw(st.integers(1, 3)), draw(st.integers(2, 5))
    vision = np.asarray(draw(st.floats(-1, 1)) * np.ones((n, length, h, w)), np.float32)
    motor = np.full((n, length, d, s), 1.0 / s, np.float32)
    arrays = {"vision": vision, "motor": motor}
    fault = draw(st.sampled_from(["none", "nan", "range", "sum", "rank", "drop", "idxd", "dtype"]))
    if fault == "nan":
        arrays[draw(st.sampled_from(["vision", "motor"]))].flat[0] = np.nan
    elif fault == "range":
        arrays["vision"].flat[-1] = draw(st.floats(1.01, 1e6))
    elif fault == "sum":
        arrays["motor"][..., 0] += draw(st.floats(0.01, 10))
    elif fault == "rank":
        key = draw(st.sampled_from(["vision", "motor"]))
        arrays[key] = arrays[key].reshape(-1)
    elif fault == "drop":
        del arrays[draw(st.sampled_from(["vision", "motor"]))]
    elif fault == "idxd":
        arrays["idxd"] = np.arange(n + 1)
    elif fault == "dtype":
        arrays["vision"] = arrays["vision"].astype(np.int32)
    return fault, arrays


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(corrupted_files())
def test_validation_accepts_good_files_and_names_the_problem_of_bad_ones(tmp_path, case):
    fault, arrays = case
    path = tmp_path / "case.npz"
    np.savez(path, **arrays)
    if fault == "none":
        data = load_sequences(path)
        assert data.vision.shape == arrays["vision"].shape
    else:
        with pytest.raises(DataFileError) as err:
            load_sequences(path)
        assert str(path) in str(err.value) and "key '" in str(err.value)


# ------------------------------------------------------------------ determinism
def test_same_seed_gives_the_same_training_curve_and_ers_scores(tmp_path, tiny_data_dir):
    losses, scores = [], []
    for i in range(2):
        d = tmp_path / str(i)
        d.mkdir()
        run_fit(d, tiny_args(d, tiny_data_dir, "--trainer.max_epochs", "12"))
        from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

        acc = EventAccumulator(str(d / "runs" / "tiny" / "version_0"))
        acc.Reload()
        losses.append([e.value for e in acc.Scalars("train/loss")])
        scores.append({t: acc.Scalars(t)[-1].value for t in acc.Tags()["scalars"] if t.startswith("test/")})
    assert len(losses[0]) == 12 and losses[0] == losses[1]
    assert scores[0] and scores[0] == scores[1]

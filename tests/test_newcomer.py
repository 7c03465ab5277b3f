"""A new user's first hour: data checked before training, entry points, the package's exports, renderers."""

from __future__ import annotations

import configparser
import importlib
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
import yaml
from conftest import ROOT, load_script, smooth_sequences

from datamodules.sequences import DataFileError, save_sequences
from pvmdnn.evaluation import recognition_nan_reason

IMAGE = (24, 32)  # the frame size configs/tiny.yaml's network is built for


def npz(path, n: int = 3, length: int = 8, image=IMAGE, seed: int = 0):
    vision, motor, joints = smooth_sequences(n, length, image, seed)
    return save_sequences(path, vision=vision, motor=motor, joints=joints)


def config_with_files(tmp_path, train, test) -> list[str]:
    """configs/tiny.yaml with the data taken from .npz files (SequenceDataModule), logs under tmp_path."""
    cfg = yaml.safe_load((ROOT / "configs" / "tiny.yaml").read_text())
    cfg["data"] = {
        "class_path": "datamodules.SequenceDataModule",
        "init_args": {"train_path": str(train), "test_path": str(test)},
    }
    cfg["trainer"]["callbacks"] = [c for c in cfg["trainer"]["callbacks"] if "ERSEvaluation" not in c["class_path"]]
    cfg["trainer"]["logger"]["init_args"]["save_dir"] = str(tmp_path / "runs")
    path = tmp_path / "files.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return ["--config", str(path)]


def test_a_bad_test_file_fails_before_the_first_training_step(tmp_path):
    train = npz(tmp_path / "train.npz")
    wrong = npz(tmp_path / "test.npz", image=(20, 32))  # frames of another size
    args = config_with_files(tmp_path, train, wrong)
    with pytest.raises(DataFileError, match=r"test\.npz.*frames are \(20, 32\)"):
        load_script("fit").main([*args, "--trainer.max_epochs", "1"])
    assert not list(tmp_path.glob("runs/**/*.ckpt"))  # not one epoch was trained
    with pytest.raises(DataFileError, match=r"missing\.npz: file not found"):
        load_script("fit").main([*args, "--data.init_args.test_path", str(tmp_path / "missing.npz")])
    assert not list(tmp_path.glob("runs/**/*.ckpt"))
    # without trainer.test after fitting, the test file is not needed and training runs
    cli = load_script("fit").main([*args, "--trainer.max_epochs", "1", "--test_after_fit", "false"])
    assert cli.trainer.current_epoch == 1


def test_a_test_only_run_checks_the_test_file_before_the_weights(tmp_path):
    train = npz(tmp_path / "train.npz")
    wrong = npz(tmp_path / "test.npz", image=(20, 32))
    garbage = tmp_path / "model.ckpt"
    garbage.write_text("not a checkpoint")  # loading it would fail differently
    args = config_with_files(tmp_path, train, wrong)
    with pytest.raises(DataFileError, match=r"test\.npz"):
        load_script("test").main([*args, "--ckpt_path", str(garbage)])


def test_console_entry_points_name_importable_callables():
    cfg = configparser.ConfigParser()
    cfg.read(ROOT / "setup.cfg")
    lines = [s for s in cfg["options.entry_points"]["console_scripts"].splitlines() if s.strip()]
    entry = dict(tuple(part.strip() for part in line.split("=")) for line in lines)
    assert set(entry) == {
        *("pvmdnn-fit", "pvmdnn-test", "pvmdnn-ers", "pvmdnn-simulate", "pvmdnn-report"),
        *("pvmdnn-evaluate", "pvmdnn-imitate", "pvmdnn-benchmark", "pvmdnn-import-tf"),
    }
    for target in entry.values():
        module, _, attr = target.partition(":")
        assert callable(getattr(importlib.import_module(module), attr)), target
        assert module.startswith("pvmdnn.commands.")  # inside the package: no sys.path edits once installed


def test_import_pvmdnn_exposes_the_module_the_ers_engine_and_the_data_modules():
    import pvmdnn
    from datamodules import PrimitivesDataModule, SequenceDataModule
    from pvmdnn.ers import ErrorRegression, ERSConfig
    from pvmdnn.lightning_module import PVMDNNModule

    assert pvmdnn.PVMDNNModule is PVMDNNModule
    assert pvmdnn.ErrorRegression is ErrorRegression and pvmdnn.ERSConfig is ERSConfig
    assert pvmdnn.PrimitivesDataModule is PrimitivesDataModule and pvmdnn.SequenceDataModule is SequenceDataModule
    assert {"PVMDNNModule", "ErrorRegression", "PrimitivesDataModule", "load_sequences"} <= set(pvmdnn.__all__)
    with pytest.raises(AttributeError):
        _ = pvmdnn.no_such_thing


def test_recognition_nan_reason():
    labels = torch.tensor([[0, 0, 0, 1, 1, 1, 2, 2, 2]])  # segments of 3 steps
    assert recognition_nan_reason(labels, object(), skip=2, steps=9) is None
    assert "segments shorter than the window" in recognition_nan_reason(labels, object(), skip=3, steps=9)
    assert "labels" in recognition_nan_reason(torch.full((1, 9), -1), object(), skip=0, steps=9)
    assert "training sequences" in recognition_nan_reason(labels, None, skip=0, steps=9)


def test_vision_bias_from_data_starts_the_output_at_the_mean_frame(tmp_path):
    train = npz(tmp_path / "train.npz", n=2)
    args = config_with_files(tmp_path, train, train)
    args += ["--trainer.max_epochs", "1", "--test_after_fit", "false", "--trainer.callbacks", "[]"]
    # lr 0: the bias stays where on_fit_start puts it
    args += ["--model.init_args.optimizer.init_args.lr", "0", "--model.init_args.lr_scheduler", "null"]
    off = load_script("fit").main(args)
    assert float(off.model.network.visual.b_out.detach()) == 0.0  # the paper's zero start
    on = load_script("fit").main([*args, "--model.init_args.vision_bias_from_data", "true"])
    mean = np.load(train)["vision"].mean()
    assert float(torch.tanh(on.model.network.visual.b_out.detach())) == pytest.approx(mean, abs=1e-5)


def run_simulate(data_dir, out, gl: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, str(ROOT / "scripts" / "simulate.py"), "--config", str(ROOT / "configs" / "tiny.yaml")]
    cmd += ["--data_dir", str(data_dir), "--out", str(out), "--no_gifs"]
    env = {**os.environ, "MUJOCO_GL": gl, "OMP_NUM_THREADS": "1"}
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600, cwd=ROOT)


def test_an_invalid_mujoco_gl_is_named_and_cached_data_need_no_renderer(tmp_path):
    bad = run_simulate(tmp_path / "empty", tmp_path / "pictures", "bogus")
    assert bad.returncode == 2, bad.stderr[-2000:]
    assert bad.stderr.strip().splitlines()[-1].startswith("error: MUJOCO_GL='bogus' is not a MuJoCo rendering backend")
    assert "Traceback" not in bad.stderr
    made = run_simulate(tmp_path / "data", tmp_path / "pictures", "egl")
    assert made.returncode == 0, made.stderr[-2000:]
    cached = run_simulate(tmp_path / "data", tmp_path / "pictures", "bogus")
    assert cached.returncode == 0, cached.stderr[-2000:]
    assert "cache valid, reused" in cached.stdout


def test_a_class_that_refuses_its_arguments_is_one_line(tmp_path, capsys):
    from pvmdnn.cli import run_script

    with pytest.raises(SystemExit) as exit_info:
        run_script(load_script("simulate").main, ["--config", str(ROOT / "configs" / "tiny.yaml"), "--length", "-3"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: length (-3) leaves a waving window")
    args = ["--config", str(ROOT / "configs" / "tiny.yaml"), "--data.init_args.length", "-3"]
    args += ["--ckpt_path", str(ROOT / "setup.cfg")]  # a file: the checkpoint is loaded only later
    with pytest.raises(SystemExit):
        run_script(load_script("test").main, args)
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: length (-3) leaves a waving window") and "Namespace(" not in err[-1]


def test_pvmdnn_traceback_shows_the_whole_story(monkeypatch, capsys):
    from pvmdnn.cli import run_script

    monkeypatch.setenv("PVMDNN_TRACEBACK", "1")
    with pytest.raises(SystemExit) as exit_info:
        run_script(load_script("simulate").main, ["--config", str(ROOT / "configs" / "tiny.yaml"), "--length", "-3"])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and "Traceback (most recent call last)" in err
    assert err.strip().splitlines()[-1].startswith("error: length (-3)")


def test_the_front_doors_stay_short():
    assert len((ROOT / "README.md").read_text()) <= 12_000  # a product page, not a manual
    assert len((ROOT / "docs" / "results.md").read_text()) <= 30_000  # the current numbers; older rows in git

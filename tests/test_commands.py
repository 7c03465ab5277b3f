"""The entry points pvmdnn-evaluate, pvmdnn-imitate, pvmdnn-benchmark and pvmdnn-import-tf: the same programs as their
scripts/*.py, with a usage text and one-line errors (run in-process, not through an installed executable)."""

from __future__ import annotations

import configparser
import importlib
import sys

import pytest
from conftest import ROOT, load_script

COMMANDS = ("evaluate", "imitate", "benchmark", "import_tf")


def entry_name(module: str) -> str:
    return "pvmdnn-" + module.replace("_", "-")


def console_scripts() -> dict[str, str]:
    cfg = configparser.ConfigParser()
    cfg.read(ROOT / "setup.cfg")
    lines = [s for s in cfg["options.entry_points"]["console_scripts"].splitlines() if s.strip()]
    return dict(tuple(part.strip() for part in line.split("=")) for line in lines)


@pytest.mark.parametrize("name", COMMANDS)
def test_the_script_and_the_entry_point_run_the_same_function(name):
    module = importlib.import_module(f"pvmdnn.commands.{name}")
    assert console_scripts()[entry_name(name)] == f"pvmdnn.commands.{name}:run"
    shim = load_script(name)
    assert shim.main is module.main and shim.run is module.run
    code = [s for s in (ROOT / "scripts" / f"{name}.py").read_text().split('"""')[-1].splitlines() if s.strip()]
    assert len(code) <= 7  # the shim: imports, the path of this checkout, run()


@pytest.mark.parametrize("name", COMMANDS)
def test_help_of_the_entry_point(name, monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", [entry_name(name), "--help"])
    with pytest.raises(SystemExit) as exit_info:
        importlib.import_module(f"pvmdnn.commands.{name}").run()
    out = capsys.readouterr().out
    assert exit_info.value.code == 0
    assert out.startswith(f"usage: {entry_name(name)} ") and "--traceback" in out  # the epilog of pvmdnn.cli


@pytest.mark.parametrize(
    "name, args, expected",
    [
        ("evaluate", [], "error: one of the arguments --run --runs is required (see --help)"),
        ("imitate", ["--ckpt_path", "best"], "error: the following arguments are required: --config (see --help)"),
        ("benchmark", ["--threads", "x"], "error: argument --threads: invalid int value: 'x' (see --help)"),
        (
            "import_tf",
            ["ckpt"],
            "error: the following arguments are required: --settings, --train_path, --out (see --help)",
        ),
    ],
)
def test_a_bad_argument_is_one_line(name, args, expected, monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", [entry_name(name), *args])
    with pytest.raises(SystemExit) as exit_info:
        importlib.import_module(f"pvmdnn.commands.{name}").run()
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and err.strip().splitlines() == [expected]


def test_a_missing_checkpoint_is_one_line_naming_the_flag_and_the_folder(tmp_path, monkeypatch, capsys):
    (tmp_path / "config.yaml").write_text("model: {}\n")
    monkeypatch.setattr(sys, "argv", ["pvmdnn-evaluate", "--run", str(tmp_path), "--ckpt", "best"])
    with pytest.raises(SystemExit) as exit_info:
        importlib.import_module("pvmdnn.commands.evaluate").run()
    err = capsys.readouterr().err.strip().splitlines()
    assert exit_info.value.code == 2 and err == [f"error: --ckpt best: no best*.ckpt in {tmp_path / 'checkpoints'}"]


def test_the_test_table_ends_with_the_cross_modal_ratios_and_what_they_mean():
    from pvmdnn.commands.test import format_table

    metrics = {
        "test/ers_vision/vision_mse": 0.02,
        "test/ers_vision/joint_rmse_deg": 15.0,
        "test/entrain_vision/joint_rmse_deg": 20.0,
        "test/entrain_vision/vision_mse": 0.03,
        "test/ers_motor/vision_mse": 0.09,
        "test/ers_motor/joint_rmse_deg": 7.0,
        "test/entrain_motor/vision_mse": 0.06,
        "test/entrain_motor/joint_rmse_deg": 9.0,
        "test/primitive_mean/vision_mse": 0.035,
        "test/primitive_mean/joint_rmse_deg": 27.0,
    }
    lines = format_table(metrics).splitlines()
    assert lines[-3].startswith("joints recalled from vision: ratio 0.75, ") and lines[-3].endswith("here better)")
    assert lines[-2].startswith("frames recalled from the joints: ratio 1.50, ") and "no better" in lines[-2]
    assert lines[-1].startswith("primitive_mean, replay: yardsticks")
    assert any(line.startswith("primitive_mean") and "27.0000" in line for line in lines[:-3])
    only_vision = {k: v for k, v in metrics.items() if "motor" not in k and "primitive" not in k}
    assert "frames recalled" not in format_table(only_vision)


def test_every_command_runs_as_a_module(tmp_path):
    import subprocess

    modules = sorted(p.stem for p in (ROOT / "pvmdnn" / "commands").glob("*.py") if p.stem != "__init__")
    assert set(COMMANDS) <= set(modules)
    for name in modules:
        assert 'if __name__ == "__main__":' in (ROOT / "pvmdnn" / "commands" / f"{name}.py").read_text(), name
    done = subprocess.run([sys.executable, "-m", "pvmdnn.commands.imitate", "--help"], capture_output=True, text=True)
    assert done.returncode == 0 and done.stdout.startswith("usage: pvmdnn-imitate")  # what `make imitate` runs

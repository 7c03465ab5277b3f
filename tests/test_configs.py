"""Every YAML in configs/ parses with the project's LightningCLI (types, class paths, keys)."""

from __future__ import annotations

import pytest
from conftest import ROOT

from pvmdnn.cli import PVMDNNCLI, ArgumentsError

CONFIGS = sorted((ROOT / "configs").glob("*.yaml"))


class ParseOnlyCLI(PVMDNNCLI):
    """Parses and validates a config without building the trainer, model or data."""

    def instantiate_classes(self) -> None:
        pass


def test_configs_exist():
    names = {p.name for p in CONFIGS}
    assert {"demo.yaml", "tiny.yaml", "quick.yaml", "paper.yaml", "ddp.yaml"} <= names


def parse(*names: str):
    """The config of ``configs/<name>`` files stacked in order (later ones overlay earlier ones)."""
    return ParseOnlyCLI(args=[a for name in names for a in ("--config", str(ROOT / "configs" / name))]).config


def is_overlay(path) -> bool:
    """Overlays go after a full config (configs/ddp.yaml); they say so on line 1."""
    return path.read_text().startswith("# Overlay")


def test_ddp_overlay_sets_the_distributed_keys():
    cli = parse("paper.yaml", "ddp.yaml")
    assert cli.trainer.strategy == "ddp" and cli.trainer.num_nodes == 1
    assert cli.trainer.max_epochs == 40000  # the base config is kept


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_config_parses(path):
    base = ["--config", str(ROOT / "configs" / "paper.yaml")] if is_overlay(path) else []
    cli = ParseOnlyCLI(args=[*base, "--config", str(path)])
    cfg = cli.config
    assert cfg.model.class_path.endswith("PVMDNNModule")
    assert cfg.data.class_path.startswith("datamodules.")


def test_a_bad_value_is_refused_with_the_key_named():
    with pytest.raises(ArgumentsError, match="max_epochs"):
        ParseOnlyCLI(args=["--config", str(ROOT / "configs" / "tiny.yaml"), "--trainer.max_epochs", "many"])


def test_quick_yaml_trains_a_fixed_schedule_in_epochs():
    """make fit gives the same model on any machine: the schedule is epochs, max_time only a guarded safety stop."""
    quick = parse("quick.yaml")
    model = quick.model.init_args
    epochs = quick.trainer.max_epochs
    assert model.lr_scheduler.init_args.T_max == epochs  # the cosine ends with the schedule
    assert model.teacher_forcing_epochs == epochs // 2  # closed loop for the second half
    callbacks = [c.class_path for c in quick.trainer.callbacks]
    assert "callbacks.TimeBudgetSchedule" not in callbacks  # nothing shrinks the schedule to the clock
    if quick.trainer.max_time is not None:
        assert "callbacks.ScheduleCutWarning" in callbacks  # a safety stop never cuts training silently
    (best,) = [c for c in quick.trainer.callbacks if c.class_path == "callbacks.ClosedLoopCheckpoint"]
    assert best.init_args.monitor == "train/epoch_loss"


def test_the_configuration_reference_is_current():
    """docs/configuration.md is made from the code's signatures and docstrings: a new key must show up there."""
    import subprocess
    import sys

    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "config_reference.py"), "--check"], capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr


#: configs/quick.yaml's ERS block in the flat layout of earlier versions (runs trained before keep evaluating).
QUICK_FLAT_ERS = {
    "window": 25,
    "iterations": 10,
    "lr": 0.1,
    "layers": {"vision": ["VF", "VM", "VS"], "motor": ["VS", "PF", "PM", "PS"]},
    "start_layers": {"motor": ["PF", "PM", "PS"]},
    "subspace": {"motor": {"VS": 32, "PM": 8, "PS": 6}},
    "subspace_scale": 2.0,
    "subspace_prior": 1.0,
    "start_intentions": True,
    "proposals": {"motor": True},
    "stop_improvement": 0.05,
}


def quick_ers():
    """quick.yaml's ERS as the LightningCLI parses and instantiates it (``model.init_args.ers``)."""

    return instantiate_ers(parse("quick.yaml").model.init_args.ers)


def instantiate_ers(ers):
    """A parsed ``model.init_args.ers`` as the LightningCLI instantiates it."""
    from jsonargparse import ArgumentParser

    from pvmdnn.ers import ERSConfig

    p = ArgumentParser()
    p.add_argument("--ers", type=ERSConfig)
    return p.instantiate_classes(p.parse_object({"ers": ers.as_dict() if hasattr(ers, "as_dict") else ers})).ers


def test_quick_yaml_ers_is_the_paper_settings_and_one_extensions_block():
    from pvmdnn.ers import ERSConfig

    config = quick_ers()
    assert isinstance(config, ERSConfig)
    assert (config.window, config.iterations, config.lr) == (25, 10, 0.1)
    assert config.extensions is not None and config.extensions.motor.proposals is True
    assert config.layers_for("vision") == ("VF", "VM", "VS") and len(config.layers_for("both")) == 6
    assert all(config.start_intentions_for(m) for m in ("vision", "motor", "both"))  # the extensions level


def test_the_flat_layout_of_earlier_versions_resolves_to_the_same_settings():
    """ERSConfig.from_mapping and upgrade_run_config read the flat ``ers`` of runs trained before."""
    import copy

    from pvmdnn.cli import upgrade_run_config
    from pvmdnn.ers import ERSConfig

    new = quick_ers()
    assert ERSConfig.from_mapping(QUICK_FLAT_ERS).resolved() == new.resolved()
    run = {"model": {"init_args": {"ers": copy.deepcopy(QUICK_FLAT_ERS)}}, "data": {"init_args": {"seed": 3}}}
    assert upgrade_run_config(run)
    upgraded = run["model"]["init_args"]["ers"]
    assert "layers" not in upgraded and set(upgraded["extensions"]) >= {"vision", "motor", "subspace_scale"}
    assert ERSConfig(**upgraded).resolved() == new.resolved()  # the new layout, read as the CLI reads it
    assert run["data"]["init_args"] == {"val_seed": 3}
    assert not upgrade_run_config(run)  # already current: nothing to rewrite
    # a checkpoint pickled with the flat ERSConfig unpickles into the new one
    old = ERSConfig.__new__(ERSConfig)
    old.__setstate__({**QUICK_FLAT_ERS, "keep_moments": False, "budget_ms": None})
    assert old.resolved() == new.resolved()


def test_a_saved_config_of_an_earlier_version_is_read_upgraded_and_left_unchanged(tmp_path):
    """``pvmdnn-test --config runs/<old run>/config.yaml``: the flat ``ers`` and the old ``seed`` key are read
    through an upgraded copy; the run's own file is not rewritten and ``best`` / ``last`` still look beside it."""
    import yaml

    cfg = yaml.safe_load((ROOT / "configs" / "quick.yaml").read_text())
    cfg["model"]["init_args"]["ers"] = dict(QUICK_FLAT_ERS, window=25, iterations=10, lr=0.1)
    cfg["data"]["init_args"]["seed"] = cfg["data"]["init_args"].pop("val_seed")
    run = tmp_path / "runs" / "quick" / "version_0"
    run.mkdir(parents=True)
    saved = run / "config.yaml"
    saved.write_text(yaml.safe_dump(cfg, sort_keys=False))
    before = saved.read_bytes()
    cli = ParseOnlyCLI(args=["--config", str(saved)])
    ers = cli.config.model.init_args.ers
    assert "extensions" in ers and "layers" not in ers
    assert instantiate_ers(ers).resolved() == quick_ers().resolved()
    assert cli.config.data.init_args.val_seed == 0
    assert cli.run_folders()[0] == saved.parent  # where --ckpt_path best / last looks
    assert saved.read_bytes() == before


@pytest.mark.parametrize(("value", "expected"), [("0", 0), ("[0, 4, 5]", [0, 4, 5]), ("null", None)])
def test_val_seed_is_one_seed_or_a_list_of_seeds_on_the_command_line(value, expected):
    cli = ParseOnlyCLI(args=["--config", str(ROOT / "configs" / "quick.yaml"), "--data.init_args.val_seed", value])
    assert cli.config.data.init_args.val_seed == expected

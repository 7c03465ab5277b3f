"""Every YAML in configs/ parses with the project's LightningCLI (types, class paths, keys)."""

from __future__ import annotations

import pytest
from conftest import ROOT

from pvmdnn.cli import PVMDNNCLI

CONFIGS = sorted((ROOT / "configs").glob("*.yaml"))


class ParseOnlyCLI(PVMDNNCLI):
    """Parses and validates a config without building the trainer, model or data."""

    def instantiate_classes(self) -> None:
        pass


def test_configs_exist():
    names = {p.name for p in CONFIGS}
    assert {"tiny.yaml", "quick.yaml", "paper.yaml", "ddp.yaml"} <= names


def test_ddp_overlay_sets_the_distributed_keys():
    cli = ParseOnlyCLI(
        args=["--config", str(ROOT / "configs" / "paper.yaml"), "--config", str(ROOT / "configs" / "ddp.yaml")]
    )
    assert cli.config.trainer.strategy == "ddp" and cli.config.trainer.num_nodes == 1
    assert cli.config.trainer.max_epochs == 40000  # the base config is kept


def parse(*names: str):
    """The config of ``configs/<name>`` files stacked in order (later ones overlay earlier ones)."""
    return ParseOnlyCLI(args=[a for name in names for a in ("--config", str(ROOT / "configs" / name))]).config


def is_overlay(path) -> bool:
    """Overlays go after a full config (configs/ddp.yaml, configs/recall.yaml); they say so on line 1."""
    return path.read_text().startswith("# Overlay")


def test_the_recall_overlay_keeps_quick_yaml_and_adds_its_aids():
    quick = ParseOnlyCLI(args=["--config", str(ROOT / "configs" / "quick.yaml")]).config
    cli = ParseOnlyCLI(
        args=["--config", str(ROOT / "configs" / "quick.yaml"), "--config", str(ROOT / "configs" / "recall.yaml")]
    )
    model, base = cli.config.model.init_args, quick.model.init_args
    assert model.pathway_swap == 0.25 and model.slow_state_penalty == 0.01
    assert {k: list(v) for k, v in model.ers.layers.items()} == {
        "vision": ["VF", "VM", "VS"],
        "motor": ["PF", "PM", "PS"],
    }
    assert model.ers.window == base.ers.window == 10
    for key in ("motor_weight", "intention_dropout", "teacher_forcing", "recognition_layers"):
        assert model[key] == base[key], key
    # the overlay pins the schedule its documented run had (quick.yaml's before it moved to batches of 4)
    assert cli.config.trainer.max_epochs == model.lr_scheduler.init_args.T_max == 1200
    assert model.optimizer.init_args.lr == 0.005 and model.teacher_forcing_epochs == 600
    assert cli.config.data.init_args.batch_size == 8
    assert quick.data.init_args.batch_size == 4 and quick.trainer.max_epochs == 900
    assert cli.config.trainer.logger.init_args.name == "recall"


def test_the_recall_from_vision_overlay_changes_only_its_recipe():
    quick = parse("quick.yaml")
    cli = parse("quick.yaml", "recall_vision.yaml")
    model, base = cli.model.init_args, quick.model.init_args
    assert model.pathway_swap == 0.5 and model.aid_pathways == "proprioceptive" and model.slow_state_penalty == 0.01
    assert list(model.proprio.tau) == [2.0, 4.0, 16.0] and list(model.proprio.units) == list(base.proprio.units)
    assert {k: list(v) for k, v in model.ers.layers.items()} == {
        "vision": ["VF", "VM", "VS"],
        "motor": ["PF", "PM", "PS"],
    }
    assert (model.ers.window, model.ers.iterations) == (20, 10)
    changed = {"proprio", "pathway_swap", "aid_pathways", "slow_state_penalty", "ers"}
    for key in set(vars(base)) - changed:
        assert model[key] == base[key], key
    assert cli.trainer.max_epochs == quick.trainer.max_epochs and cli.data == quick.data
    assert cli.trainer.logger.init_args.name == "recall_vision"


def test_the_long_recall_overlay_is_recall_vision_four_times_longer_with_visual_resets():
    """configs/recall_long.yaml: C-long of docs/results.md, stacked on quick.yaml + recall_vision.yaml."""
    base = parse("quick.yaml", "recall_vision.yaml")
    cli = parse("quick.yaml", "recall_vision.yaml", "recall_long.yaml")
    model, ref = cli.model.init_args, base.model.init_args
    assert cli.trainer.max_epochs == model.lr_scheduler.init_args.T_max == 3600
    assert model.lr_scheduler.init_args.eta_min == ref.lr_scheduler.init_args.eta_min
    assert model.teacher_forcing_epochs == 1800 and cli.trainer.check_val_every_n_epoch == 200
    assert model.pathway_reset == 0.3 and model.pathway_swap == ref.pathway_swap == 0.5
    assert dict(model.aid_pathways) == {"pathway_swap": "proprioceptive", "pathway_reset": "visual"}
    assert (model.ers.window, model.ers.iterations, model.ers.lr) == (30, 10, 0.1)
    assert {k: list(v) for k, v in model.ers.layers.items()} == {
        "vision": ["VF", "VM", "VS"],
        "motor": ["VS", "PF", "PM", "PS"],
    }
    assert {k: list(v) for k, v in model.ers.start_layers.items()} == {"motor": ["PF", "PM", "PS"]}
    changed = {"lr_scheduler", "teacher_forcing_epochs", "pathway_reset", "aid_pathways", "ers"}
    for key in set(vars(ref)) - changed:
        assert model[key] == ref[key], key
    assert cli.data == base.data and cli.seed_everything == base.seed_everything
    assert cli.trainer.logger.init_args.name == "recall_long"


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_config_parses(path):
    base = ["--config", str(ROOT / "configs" / "paper.yaml")] if is_overlay(path) else []
    cli = ParseOnlyCLI(args=[*base, "--config", str(path)])
    cfg = cli.config
    assert cfg.model.class_path.endswith("PVMDNNModule")
    assert cfg.data.class_path.startswith("datamodules.")
    assert cfg.trainer.inference_mode is False, "ERS in trainer.test needs inference_mode: false"


def test_a_bad_value_is_refused_with_the_key_named(capsys):
    with pytest.raises(SystemExit):
        ParseOnlyCLI(args=["--config", str(ROOT / "configs" / "tiny.yaml"), "--trainer.max_epochs", "many"])
    assert "max_epochs" in capsys.readouterr().err


def test_the_1200_epoch_overlay_restores_the_earlier_schedule():
    cli = ParseOnlyCLI(
        args=["--config", str(ROOT / "configs" / "quick.yaml"), "--config", str(ROOT / "configs" / "quick_1200.yaml")]
    )
    model = cli.config.model.init_args
    assert cli.config.trainer.max_epochs == model.lr_scheduler.init_args.T_max == 1200
    assert model.optimizer.init_args.lr == 0.005 and model.teacher_forcing_epochs == 600
    assert cli.config.data.init_args.batch_size == 8
    assert model.motor_weight == 50.0 and model.intention_dropout == 0.2  # the rest is quick.yaml's

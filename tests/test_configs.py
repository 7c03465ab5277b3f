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
    assert {"demo.yaml", "tiny.yaml", "quick.yaml", "quick_dec16.yaml", "paper.yaml", "ddp.yaml"} <= names


def parse(*names: str):
    """The config of ``configs/<name>`` files stacked in order (later ones overlay earlier ones)."""
    return ParseOnlyCLI(args=[a for name in names for a in ("--config", str(ROOT / "configs" / name))]).config


def without(cfg, *keys: str):
    """A copy of a parsed config with the given dotted keys removed, to compare the rest."""
    cfg = cfg.clone()
    for key in keys:
        del cfg[key]
    return cfg


def is_overlay(path) -> bool:
    """Overlays go after a full config (configs/ddp.yaml, configs/recall.yaml); they say so on line 1."""
    return path.read_text().startswith("# Overlay")


def test_ddp_overlay_sets_the_distributed_keys():
    cli = parse("paper.yaml", "ddp.yaml")
    assert cli.trainer.strategy == "ddp" and cli.trainer.num_nodes == 1
    assert cli.trainer.max_epochs == 40000  # the base config is kept


def test_the_recall_overlay_keeps_quick_yaml_and_adds_its_aids():
    quick = parse("quick_dec16.yaml")
    cli = parse("quick_dec16.yaml", "recall.yaml")
    model, base = cli.model.init_args, quick.model.init_args
    assert model.pathway_swap == 0.25 and model.slow_state_penalty == 0.01
    assert {k: list(v) for k, v in model.ers.layers.items()} == {
        "vision": ["VF", "VM", "VS"],
        "motor": ["PF", "PM", "PS"],
    }
    assert model.ers.window == base.ers.window == 10
    for key in ("motor_weight", "intention_dropout", "teacher_forcing", "recognition_layers"):
        assert model[key] == base[key], key
    # the overlay pins the schedule its documented run had (quick.yaml's before it moved to batches of 4)
    assert cli.trainer.max_epochs == model.lr_scheduler.init_args.T_max == 1200
    assert model.optimizer.init_args.lr == 0.005 and model.teacher_forcing_epochs == 600
    assert cli.data.init_args.batch_size == 8
    assert quick.data.init_args.batch_size == 4 and quick.trainer.max_epochs == 900
    assert cli.trainer.logger.init_args.name == "recall"


def test_the_recall_from_vision_overlay_changes_only_its_recipe():
    quick = parse("quick_dec16.yaml")
    cli = parse("quick_dec16.yaml", "recall_vision.yaml")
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
    """configs/recall_long.yaml: C-long of docs/results.md, stacked on quick.yaml."""
    base = parse("quick.yaml")
    cli = parse("quick.yaml", "recall_long.yaml")
    # the stack C-long was first trained and documented as gives the same config, but for quick.yaml's
    # TimeBudgetSchedule (since December 17; it changes nothing where 3600 epochs fit into max_time)
    documented = parse("quick_dec16.yaml", "recall_vision.yaml", "recall_long.yaml")
    assert without(cli, "config", "trainer.callbacks") == without(documented, "config", "trainer.callbacks")
    callbacks = [c.class_path for c in cli.trainer.callbacks]
    assert [c for c in callbacks if c != "callbacks.TimeBudgetSchedule"] == [
        c.class_path for c in documented.trainer.callbacks
    ]
    assert "callbacks.TimeBudgetSchedule" in callbacks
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
    assert model.ers.start_intentions is False and ref.ers.start_intentions is True  # C-long's ERS starts neutral
    changed = {
        "lr_scheduler",
        "teacher_forcing_epochs",
        "pathway_reset",
        "aid_pathways",
        "ers",
        "lr_scales",
        "intention_dropout",
    }
    assert model.lr_scales is None  # one learning rate, as C-long was trained
    assert model.intention_dropout == 0.2 and ref.intention_dropout == 0.1  # C-long's, not quick.yaml's since Dec 18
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


def test_a_bad_value_is_refused_with_the_key_named():
    with pytest.raises(ArgumentsError, match="max_epochs"):
        ParseOnlyCLI(args=["--config", str(ROOT / "configs" / "tiny.yaml"), "--trainer.max_epochs", "many"])


def test_the_1200_epoch_overlay_restores_the_earlier_schedule():
    cli = parse("quick_dec16.yaml", "quick_1200.yaml")
    model = cli.model.init_args
    assert cli.trainer.max_epochs == model.lr_scheduler.init_args.T_max == 1200
    assert model.optimizer.init_args.lr == 0.005 and model.teacher_forcing_epochs == 600
    assert cli.data.init_args.batch_size == 8
    assert model.motor_weight == 50.0 and model.intention_dropout == 0.2  # the rest is quick_dec16.yaml's


def test_quick_yaml_is_quick_dec16_with_the_recall_from_vision_recipe():
    """Today's quick.yaml = quick_dec16.yaml + recall_vision.yaml, with ERS on proprioception moving V_S too."""
    quick, old = parse("quick.yaml"), parse("quick_dec16.yaml")
    stacked = parse("quick_dec16.yaml", "recall_vision.yaml")
    model = quick.model.init_args
    assert list(model.proprio.tau) == [2.0, 4.0, 16.0] and list(old.model.init_args.proprio.tau) == [2.0, 4.0, 8.0]
    assert model.pathway_swap == 0.5 and model.slow_state_penalty == 0.01
    # P alone is swapped, as in recall_vision.yaml; either pathway starts neutral (since December 18)
    assert dict(model.aid_pathways) == {"pathway_swap": "proprioceptive", "intention_dropout": "both"}
    assert stacked.model.init_args.aid_pathways == "proprioceptive"
    assert (model.ers.window, model.ers.iterations, model.ers.lr) == (25, 10, 0.1)
    assert {k: list(v) for k, v in model.ers.layers.items()} == {
        "vision": ["VF", "VM", "VS"],
        "motor": ["VS", "PF", "PM", "PS"],
    }
    assert {k: list(v) for k, v in model.ers.start_layers.items()} == {"motor": ["PF", "PM", "PS"]}
    assert model.ers.start_intentions is True  # both conditions start from the learned intentions
    # the training is recall_vision.yaml's but for the visual pathway's learning rate (lr_scales, since December
    # 17) and intention dropout on either pathway, on a tenth of the sequences (since December 18); trainer.test's
    # ERS, the time cap, the schedule's fit into it (TimeBudgetSchedule) and the run's name differ too
    differ = ("config", "model.init_args.ers", "trainer.max_time", "trainer.logger.init_args.name", "trainer.callbacks")
    lr, aids, drop = "model.init_args.lr_scales", "model.init_args.aid_pathways", "model.init_args.intention_dropout"
    assert without(quick, *differ, lr, aids, drop) == without(stacked, *differ, lr, aids, drop)
    assert model.intention_dropout == 0.1 and stacked.model.init_args.intention_dropout == 0.2  # since December 18
    faster = {"network.visual", "network.initial_states"}  # the visual pathway and every initial state
    assert dict(model.lr_scales) == dict.fromkeys(faster, 1.43) and stacked.model.init_args.lr_scales is None
    assert model.optimizer.init_args.lr * 1.43 == pytest.approx(0.005, rel=1e-3)  # "batches of 4, lr 0.005"
    budget = [c for c in quick.trainer.callbacks if c.class_path == "callbacks.TimeBudgetSchedule"]
    others = [c for c in quick.trainer.callbacks if c not in budget]
    assert len(budget) == 1 and [c.class_path for c in others] == [c.class_path for c in stacked.trainer.callbacks]
    # and the best checkpoint ranks the epoch's mean loss (since December 17), not the last batch's
    (best,) = [c for c in others if c.class_path == "callbacks.ClosedLoopCheckpoint"]
    assert best.init_args.monitor == "train/epoch_loss"
    assert quick.trainer.max_time == old.trainer.max_time == "00:00:20:00"
    assert quick.trainer.logger.init_args.name == old.trainer.logger.init_args.name == "quick"
    assert old.model.init_args.pathway_swap == 0.0 and old.model.init_args.ers.window == 10

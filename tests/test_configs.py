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
    assert {"tiny.yaml"} <= names


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_config_parses(path):
    cli = ParseOnlyCLI(args=["--config", str(path)])
    cfg = cli.config
    assert cfg.model.class_path.endswith("PVMDNNModule")
    assert cfg.data.class_path.startswith("datamodules.")
    assert cfg.trainer.inference_mode is False, "ERS in trainer.test needs inference_mode: false"


def test_a_bad_value_is_refused_with_the_key_named(capsys):
    with pytest.raises(SystemExit):
        ParseOnlyCLI(args=["--config", str(ROOT / "configs" / "tiny.yaml"), "--trainer.max_epochs", "many"])
    assert "max_epochs" in capsys.readouterr().err

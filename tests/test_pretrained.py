"""Pretrained networks (pvmdnn.pretrained): weights-only safetensors, the SHA-256 check, --pretrained."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
import yaml

from pvmdnn import pretrained
from pvmdnn.cli import run_script

pytestmark = pytest.mark.filterwarnings("ignore:ClosedLoopCheckpoint saved no checkpoint")
TINY_ERS = ["--model.init_args.ers", '{"window": 2, "iterations": 1}', "--model.init_args.test_steps", "4"]


@pytest.fixture(scope="module")
def exported(tiny_trained_run, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("weights")
    p = pretrained.export(tiny_trained_run, tiny_trained_run / "checkpoints" / "last.ckpt", "tiny", out, {"x": 1.0})
    return p.weights


def test_the_module_loads_from_the_weights_alone(exported, tiny_trained_run):
    from pvmdnn.checkpointing import load_weights

    module = pretrained.load_module(exported)
    reference = pretrained.load_module(exported)
    load_weights(reference, tiny_trained_run / "checkpoints" / "last.ckpt")
    for k, v in reference.state_dict().items():
        assert torch.equal(module.state_dict()[k], v), k
    assert not module.training


def test_export_writes_weights_config_and_record(exported, tiny_trained_run):
    record = json.loads(exported.with_suffix(".json").read_text())
    assert record["sha256"] == pretrained.file_sha256(exported) and record["bytes"] == exported.stat().st_size
    assert record["hyper_parameters"]["visual"]["channels"] == [2, 3, 4]  # configs/tiny.yaml, plain JSON
    assert record["scores"] == {"x": 1.0}
    config = yaml.safe_load(exported.with_suffix(".yaml").read_text())
    assert config["model"] == yaml.safe_load((tiny_trained_run / "config.yaml").read_text())["model"]
    assert exported.read_bytes()[8:9] == b"{"  # safetensors: an 8-byte header length, then a JSON header


def test_the_pretrained_network_scores_as_its_run(exported, tiny_trained_run, tmp_path, monkeypatch):
    from pvmdnn.commands import test

    monkeypatch.setenv(pretrained.CACHE_ENV, str(tmp_path / "cache"))
    run = test.main(["--config", str(tiny_trained_run / "config.yaml"), "--ckpt_path", "last", *TINY_ERS])
    again = test.main(["--pretrained", str(exported), *TINY_ERS])
    assert run and again == run
    folder = next((tmp_path / "cache").iterdir())
    assert folder.name == f"tiny-{pretrained.find(exported).sha256[:12]}"


def test_ers_takes_the_pretrained_network(exported, tmp_path, monkeypatch):
    from pvmdnn.commands import ers

    monkeypatch.setenv(pretrained.CACHE_ENV, str(tmp_path / "cache"))
    scores = ers.main(
        [
            "--pretrained",
            str(exported),
            "--steps",
            "4",
            "--window",
            "2",
            "--iterations",
            "1",
            "--out",
            str(tmp_path / "ers"),
        ]
    )
    assert scores["ers_iterations"] == 1.0 and (tmp_path / "ers" / "fig3_ers_vision.png").is_file()


def test_a_file_that_does_not_match_its_hash_is_refused_in_one_line(exported, tmp_path, monkeypatch, capsys):
    from pvmdnn.commands import test

    for suffix in (".safetensors", ".json", ".yaml"):
        (tmp_path / f"bad{suffix}").write_bytes(exported.with_suffix(suffix).read_bytes())
    raw = bytearray((tmp_path / "bad.safetensors").read_bytes())
    raw[-3] ^= 0x01
    (tmp_path / "bad.safetensors").write_bytes(bytes(raw))
    monkeypatch.setenv(pretrained.CACHE_ENV, str(tmp_path / "cache"))
    with pytest.raises(SystemExit):
        run_script(test.main, ["--pretrained", str(tmp_path / "bad.safetensors")])
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "does not match the recorded" in err[0]
    assert not (tmp_path / "cache").exists() or not list((tmp_path / "cache").rglob("*.ckpt"))


def test_an_unknown_name_lists_the_shipped_ones(capsys):
    from pvmdnn.commands import test

    with pytest.raises(SystemExit):
        run_script(test.main, ["--pretrained", "no-such-network"])
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: --pretrained no-such-network: no such network (shipped: ")


@pytest.mark.parametrize("name", pretrained.available())
def test_each_shipped_network_matches_its_hash_and_loads_into_its_config(name, tmp_path):
    p = pretrained.find(name)
    module = pretrained.load_module(name)  # raises if the file does not match its record
    assert p.record["bytes"] < 8 * 2**20 and p.record["scores"]
    assert torch.isfinite(module.network.initial_states["PS"]).all()
    dm = pretrained.load_datamodule(name, data_dir=str(tmp_path))  # simulates its data
    assert dm.model_sizes()["num_sequences"] == module.network.num_sequences

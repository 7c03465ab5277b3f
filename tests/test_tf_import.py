"""The authors' trained network, imported from their TensorFlow checkpoint (pvmdnn-import-tf), on the real files.

The folder is ``PVMDNN_AUTHORS_DIR`` (default ``../shared/data/authors`` beside the checkout) and the
training file ``PVMDNN_AUTHORS_TRAIN`` (default ``icubOnScreen_4864_minMax1_2.npz`` in the folder above it);
the tests are skipped, with that reason, only where those files are absent.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
import torch
import yaml
from conftest import ROOT
from test_tf_checkpoint import write_bundle

from pvmdnn.cli import run_script
from pvmdnn.commands import import_tf
from pvmdnn.tf_checkpoint import read_bundle

AUTHORS = Path(os.environ.get("PVMDNN_AUTHORS_DIR", ROOT.parent / "shared" / "data" / "authors"))
TRAIN = Path(os.environ.get("PVMDNN_AUTHORS_TRAIN", AUTHORS.parent / "icubOnScreen_4864_minMax1_2.npz"))
PREFIX = AUTHORS / "netInform.ckpt_epoch_100000"
SETTINGS = AUTHORS / "settings.ini"
ER4 = AUTHORS / "icubOnScreen_4864_minMax1_er_4.npz"  # the release's ERS example
NEEDED = [Path(f"{PREFIX}.index"), Path(f"{PREFIX}.data-00000-of-00001"), SETTINGS, TRAIN, ER4]
MISSING = [str(p) for p in NEEDED if not p.is_file()]
pytestmark = pytest.mark.skipif(bool(MISSING), reason=f"the authors' files are absent: {MISSING}")


def import_args(out: Path, prefix: Path = PREFIX, settings: Path = SETTINGS) -> list[str]:
    return [
        str(prefix),
        "--settings",
        str(settings),
        "--train_path",
        str(TRAIN),
        "--out",
        str(out),
        "--base_config",
        str(ROOT / "configs" / "recorded.yaml"),
        "--test_path",
        str(ER4),
    ]


@pytest.fixture(scope="module")
def imported(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("authors") / "run"
    import_tf.main(import_args(out))
    return out


@pytest.fixture(scope="module")
def loaded(imported):
    from pvmdnn.commands.evaluate import load_run

    model, dm, _ = load_run(imported, "best", [])
    return model, dm


def test_the_run_folder_holds_a_config_a_checkpoint_and_the_report(imported):
    config = yaml.safe_load((imported / "config.yaml").read_text())
    init = config["model"]["init_args"]
    assert (init["impl"], init["dynamics"], init["loss_reduction"]) == ("reference", "release", "mean")
    assert init["visual"]["channels"] == [4, 8, 12] and init["proprio"]["tau"] == [2.0, 4.0, 8.0]
    assert config["data"]["init_args"]["train_path"] == str(TRAIN.resolve())
    assert config["data"]["init_args"]["test_path"] == str(ER4.resolve())
    assert (imported / "checkpoints" / "best.ckpt").is_file()
    report = yaml.safe_load((imported / "import.json").read_text())
    assert len(report["mapped"]) == 30
    assert "w_vision_out" in report["ignored"] and "b_vision_out" in report["ignored"]
    assert report["ignored_unknown"] == []
    assert report["release_ers"] == {"window": 20, "iterations": 100, "lr": 0.1, "loss_type": 1}


def test_the_learned_initial_states_are_the_checkpoints(loaded):
    model, _ = loaded
    raw = read_bundle(PREFIX, {"init_v2_h", "init_p3_h"})
    got = model.network.initial_states
    torch.testing.assert_close(got["VM"], torch.from_numpy(raw["init_v2_h"]).permute(0, 3, 1, 2))
    torch.testing.assert_close(got["PS"], torch.from_numpy(raw["init_p3_h"]).reshape(2, 10))


def parity_scores(model, dm, dynamics: str) -> dict[str, float]:
    """Closed-loop (Experiment 1) and open-loop one-step scores on the training file under ``dynamics``."""
    from pvmdnn.dynamics import DYNAMICS
    from pvmdnn.evaluation import generation_scores, joint_rmse_deg, vision_mse

    net, batch = model.network, dm.training_batch()
    saved, net.dynamics = net.dynamics, DYNAMICS[dynamics]
    try:
        closed, _ = generation_scores(net, dm.codec, batch)
        with torch.no_grad():
            u0 = net.learned_initial_internal(batch["idxd"])
            r = net.observe(u0, batch["vision"][:, :-1], batch["motor"][:, :-1])
    finally:
        net.dynamics = saved
    return {
        "closed_frames": closed["vision_mse"],
        "closed_joints": closed["joint_rmse_deg"],
        "mean_frame": closed["mean_frame_mse"],
        "open_frames": vision_mse(r.vision, batch["vision"][:, 1:]),
        "open_joints": joint_rmse_deg(dm.codec, r.motor, batch["joints"][:, 1:]),
    }


def test_their_network_regenerates_their_recordings_under_the_release_dynamics(loaded):
    model, dm = loaded
    assert dm.training_batch()["vision"].shape[1] == 81  # frames 0-80: outputs t scored against frames 1-80
    s = parity_scores(model, dm, "release")
    assert s["closed_frames"] <= 0.005 and s["closed_joints"] <= 0.5, s
    assert s["open_frames"] <= 0.006 and s["open_joints"] <= 0.5, s
    assert s["mean_frame"] == pytest.approx(0.040, abs=0.001)
    paper = parity_scores(model, dm, "paper")  # the same weights under Eq. (1)-(4) as printed regenerate nothing
    assert paper["closed_frames"] > 2 * s["mean_frame"] and paper["closed_joints"] > 20, paper


def test_scoring_commands_take_the_run_folder(imported, capsys):
    from pvmdnn.commands import test as test_command

    ers = '{"window": 4, "iterations": 2, "lr": 0.1}'
    metrics = test_command.main(
        [
            "--config",
            str(imported / "config.yaml"),
            "--ckpt_path",
            "best",
            "--model.init_args.ers",
            ers,
            "--model.init_args.test_steps",
            "6",
        ]
    )
    for condition in ("ers_vision", "ers_motor", "entrain_vision", "entrain_motor"):
        assert torch.isfinite(torch.tensor(metrics[f"test/{condition}/vision_mse"])), condition
    assert "ers_vision" in capsys.readouterr().out


def test_report_and_ers_take_the_run_folder(imported, tmp_path):
    from pvmdnn.commands import ers, report

    tiny = ["--steps", "4", "--window", "4", "--iterations", "2"]
    out = report.main(["--run", str(imported), *tiny, "--out", str(tmp_path / "report")])
    assert out["experiment1"]["vision_mse"] <= 0.005
    assert (tmp_path / "report" / "results.md").is_file() and (tmp_path / "report" / "fig2b_frames.png").is_file()
    scores = ers.main(["--config", str(imported / "config.yaml"), "--ckpt_path", "best", *tiny, "--out", str(tmp_path)])
    assert scores["ers_iterations"] == 2.0 and (tmp_path / "fig3_ers_vision.png").is_file()


def test_fit_fine_tunes_from_the_import(imported, tmp_path):
    from pvmdnn.checkpointing import load_weights
    from pvmdnn.commands import fit
    from pvmdnn.commands.evaluate import load_run

    fit.main(
        [
            "--config",
            str(imported / "config.yaml"),
            "--ckpt_path",
            str(imported / "checkpoints" / "best.ckpt"),
            "--trainer.max_epochs",
            "1",
            "--trainer.logger.init_args.save_dir",
            str(tmp_path / "runs"),
            "--test_after_fit",
            "false",
        ]
    )
    last = sorted((tmp_path / "runs").glob("authors_finetune/version_0/checkpoints/last.ckpt"))
    assert last, f"fit wrote no last.ckpt: {sorted(map(str, (tmp_path / 'runs').rglob('*')))}"
    model, dm, _ = load_run(imported, "best", [])
    before = {k: p.detach().clone() for k, p in model.network.named_parameters()}
    checkpoint = load_weights(model, last[-1])
    assert checkpoint["epoch"] == 0 and checkpoint["global_step"] == 1  # one Adam step from the import
    lr = checkpoint["optimizer_states"][0]["param_groups"][0]["lr"]  # the import's optimiser, resumed
    for k, p in model.network.named_parameters():  # Adam's first step moves every parameter by about lr
        step = (p.detach() - before[k]).abs().max().item()
        assert 0.5 * lr < step <= 1.01 * lr, (k, step, lr)
    after = parity_scores(model, dm, "release")
    assert after["closed_frames"] < 0.5 * after["mean_frame"]  # still their network, not a fresh one


# ---------------------------------------------------------------- errors: one line, nothing written
def error_line(args: list[str], capsys) -> str:
    with pytest.raises(SystemExit) as info:
        run_script(import_tf.main, args)
    assert info.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    return lines[0]


@pytest.fixture(scope="module")
def real_tensors():
    return read_bundle(PREFIX)


def test_a_missing_or_misshapen_tensor_is_named(real_tensors, tmp_path, capsys):
    missing = {k: v for k, v in real_tensors.items() if k != "p2/Linear/Matrix"}
    write_bundle(tmp_path / "missing", missing)
    line = error_line(import_args(tmp_path / "out", tmp_path / "missing"), capsys)
    assert "no tensor 'p2/Linear/Matrix'" in line
    bad = dict(real_tensors, **{"v2/RC/Matrix": real_tensors["v2/RC/Matrix"][:, :, :4]})
    write_bundle(tmp_path / "bad", bad)
    line = error_line(import_args(tmp_path / "out", tmp_path / "bad"), capsys)
    assert "tensor 'v2/RC/Matrix' has shape (2, 2, 4, 8)" in line and "v2_unit" in line
    assert not (tmp_path / "out").exists()


def copy_checkpoint(tmp_path: Path) -> Path:
    for suffix in (".index", ".data-00000-of-00001"):
        shutil.copy(f"{PREFIX}{suffix}", tmp_path / f"net{suffix}")
    return tmp_path / "net"


def test_a_truncated_or_corrupt_data_file_is_refused(tmp_path, capsys):
    prefix = copy_checkpoint(tmp_path)
    data = Path(f"{prefix}.data-00000-of-00001")
    raw = data.read_bytes()
    data.write_bytes(raw[: len(raw) // 2])
    assert "truncated" in error_line(import_args(tmp_path / "out", prefix), capsys)
    flipped = bytearray(raw)
    flipped[len(raw) - 100] ^= 0x01
    data.write_bytes(bytes(flipped))
    assert "does not match its stored CRC32C" in error_line(import_args(tmp_path / "out", prefix), capsys)
    assert not (tmp_path / "out").exists() and not list(tmp_path.glob(".out.*"))


@pytest.mark.parametrize(
    "key,value,expected",
    [
        ("v1_unit", "5", "tensor 'v1/CONV_VALID/Matrix' has shape (5, 5, 1, 4)"),
        ("originalNumberOfPrimitives", "3", "originalNumberOfPrimitives = 3"),
        ("v2_msize_w", "30", "v2_msize 21 x 30 disagrees with"),
        ("enableLateral_mid_visionToProp", "1", "enableLateral_mid_visionToProp = 1"),
        ("p1_tau", "fast", "p1_tau = 'fast' is not a float"),
    ],
)
def test_a_settings_file_that_disagrees_is_named(tmp_path, capsys, key, value, expected):
    lines = SETTINGS.read_text().splitlines()
    hits = [i for i, line in enumerate(lines) if line.split(":")[0].split("=")[0].strip() == key]
    assert len(hits) == 1
    lines[hits[0]] = f"{key}: {value}"
    settings = tmp_path / "settings.ini"
    settings.write_text("\n".join(lines))
    line = error_line(import_args(tmp_path / "out", settings=settings), capsys)
    assert expected in line, line
    assert not (tmp_path / "out").exists()


def test_an_existing_folder_is_never_written_over(imported, capsys):
    before = sorted(p.name for p in imported.iterdir())
    assert "already exists" in error_line(import_args(imported), capsys)
    assert sorted(p.name for p in imported.iterdir()) == before


@pytest.mark.parametrize("modality", ["vision", "motor"])
def test_online_ers_step_by_step_is_the_batch_run_on_their_network(loaded, modality):
    import copy

    from test_online_ers import stream

    from pvmdnn import OnlineERS
    from pvmdnn.ers import ErrorRegression, ERSConfig

    model, dm = loaded
    net = copy.deepcopy(model.network).double()
    batch = dm.training_batch()
    vision, motor = batch["vision"][:1, :9].double(), batch["motor"][:1, :9].double()
    config = ERSConfig(window=3, iterations=3, lr=0.1)  # the window slides from step 3 on
    run = ErrorRegression(net, config).run(vision, motor, steps=8, modality=modality, record="all")
    online = stream(OnlineERS(net, config, modality), vision, motor, modality, 8)
    for t, o in enumerate(online):
        torch.testing.assert_close(o.vision, run.vision[:, t], rtol=0, atol=1e-10)
        torch.testing.assert_close(o.motor, run.motor[:, t], rtol=0, atol=1e-10)
        for k, x in run.activations.items():
            torch.testing.assert_close(o.activations[k], x[:, t], rtol=0, atol=1e-10)
    assert bool((run.iterations[:, 1:] == 3).all())  # every step after frame 0 ran its updates


def test_evaluate_takes_the_run_folder_and_an_unlabelled_test_file(imported, tmp_path):
    from pvmdnn.commands import evaluate

    out = tmp_path / "eval.json"
    args = ["--run", str(imported), "--rows", "paper ERS", "--out", str(out), "--no-progress"]
    evaluate.main([*args, "--model.init_args.test_steps", "3"])
    table = out.with_suffix(".md").read_text()
    row = next(line for line in table.splitlines() if line.startswith("| paper ERS |"))
    assert "n/a" in row  # er_4 has no labels: no recognition, and no crash

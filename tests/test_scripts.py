"""The user-facing scripts on a tiny trained run: test.py, ers.py, report.py."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import load_script, tiny_args
from PIL import Image

from pvmdnn.evaluation import CONDITIONS


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, tiny_data_dir) -> Path:
    tmp = tmp_path_factory.mktemp("scripts")
    cli = load_script("fit").main(
        tiny_args(tmp, tiny_data_dir, "--trainer.max_epochs", "3", "--test_after_fit", "false")
    )
    return Path(cli.trainer.logger.log_dir)


def test_test_script_prints_a_table_of_all_conditions(run_dir, capsys):
    metrics = load_script("test").main(
        ["--config", str(run_dir / "config.yaml"), "--ckpt_path", str(run_dir / "checkpoints" / "last.ckpt")]
    )
    out = capsys.readouterr().out
    for condition in CONDITIONS:
        assert condition in out
        assert f"test/{condition}/joint_rmse_deg" in metrics
    with pytest.raises(SystemExit, match="no such checkpoint"):
        load_script("test").main(["--config", str(run_dir / "config.yaml"), "--ckpt_path", str(run_dir / "nope.ckpt")])


def test_test_script_saves_no_config_and_can_be_rerun(run_dir, tmp_path, monkeypatch):
    """Scoring a checkpoint writes nothing: without a logger Lightning would save config.yaml in the cwd
    and refuse a second run there."""
    monkeypatch.chdir(tmp_path)
    args = ["--config", str(run_dir / "config.yaml"), "--ckpt_path", str(run_dir / "checkpoints" / "last.ckpt")]
    args += ["--trainer.logger", "false", "--model.init_args.test_conditions", "[entrain_vision]"]
    first = load_script("test").main(args)
    second = load_script("test").main(args)
    assert list(tmp_path.iterdir()) == []
    assert first["test/entrain_vision/joint_rmse_deg"] == second["test/entrain_vision/joint_rmse_deg"]


def test_ers_script_writes_figures_and_a_gif(run_dir, tmp_path, capsys):
    scores = load_script("ers").main(
        [
            "--config",
            str(run_dir / "config.yaml"),
            "--ckpt_path",
            str(run_dir / "checkpoints" / "last.ckpt"),
            "--window",
            "4",
            "--iterations",
            "2",
            "--steps",
            "12",
            "--out",
            str(tmp_path),
        ]
    )
    assert set(scores) == {"vision_mse", "joint_rmse_deg", "recognition_acc", "gesture_type_acc", "ers_iterations"}
    assert scores["ers_iterations"] == 2.0  # the mean Adam updates per step (t >= 1)
    assert "step 12/12" in capsys.readouterr().out  # progress
    for name in ("fig3_ers_vision.png", "fig4_ers_vision.png"):
        assert Image.open(tmp_path / name).size[0] > 300
    gif = Image.open(tmp_path / "ers_vision.gif")
    assert gif.n_frames > 1 and gif.size[0] == 2 * gif.size[1] * 32 // 24  # observed | predicted


def test_ers_script_passes_layers_and_start_layers(run_dir, tmp_path):
    def run(*extra: str) -> dict:
        base = ["--config", str(run_dir / "config.yaml"), "--ckpt_path", str(run_dir / "checkpoints" / "last.ckpt")]
        base += ["--condition", "ers_motor", "--window", "3", "--iterations", "2", "--steps", "8"]
        return load_script("ers").main([*base, "--out", str(tmp_path), *extra])

    layers = run("--layers", "VS", "PF", "PM", "PS")
    held = run("--layers", "VS", "PF", "PM", "PS", "--start_layers", "PF", "PM", "PS")
    assert held["vision_mse"] != layers["vision_mse"]  # V_S left alone while the window starts at s = 0
    with pytest.raises(ValueError, match="start_layers"):
        run("--layers", "PF", "PM", "PS", "--start_layers", "VS")
    sub = run("--subspace", "VS:2", "--subspace_scale", "2")
    assert sub["vision_mse"] != run()["vision_mse"]  # V_S moved within its training states' subspace
    pulled = run("--subspace", "VS:2", "--subspace_scale", "2", "--subspace_prior", "10")
    assert pulled["vision_mse"] != sub["vision_mse"]  # and pulled towards the nearest of those states
    with pytest.raises(ValueError, match="subspace_prior"):
        run("--subspace_prior", "1")  # without a subspace
    intended = run("--layers", "VS", "PF", "PM", "PS", "--start_layers", "PF", "PM", "PS", "--start_intentions")
    assert intended["vision_mse"] != held["vision_mse"]  # the first windows start from the learned intentions
    assert run("--proposals")["vision_mse"] != run()["vision_mse"]  # sliding windows jump to the repertoire
    with pytest.raises(SystemExit, match="LAYER:K"):
        run("--subspace", "VS")
    with pytest.raises(ValueError, match="ers.subspace"):
        run("--subspace", "VX:2")


def test_report_script_writes_results_and_figures(run_dir, tmp_path):
    load_script("report").main(
        [
            "--run",
            str(run_dir),
            "--ckpt",
            "last",
            "--out",
            str(tmp_path),
            "--window",
            "4",
            "--iterations",
            "2",
            "--steps",
            "10",
            "--segment_starts",
            "--model.init_args.ers.unoptimised_start",
            "{vision: carry, motor: neutral}",  # an override of the run's config, as on the LightningCLI
            "--model.init_args.ers.subspace",
            "{motor: {VS: 2}}",  # taken from the training sequences, for the segment starts too
        ]
    )
    results = json.loads((tmp_path / "results.json").read_text())
    assert results["ers"]["subspace"] == {"motor": {"VS": 2}}
    assert set(results["experiment2"]) == set(CONDITIONS)
    assert set(results["replay"]) == {"replay", "primitive_mean"}
    assert results["replay"]["replay"]["joint_rmse_deg"] >= 0
    assert results["experiment1"]["mean_frame_mse"] > 0
    assert {"vision_mse_visual_neutral", "joint_rmse_deg_proprio_neutral", "joint_rmse_deg_proprio_reset"} <= set(
        results["coupling"]
    )
    assert "joint_rmse_deg_proprio_swap" in results["coupling"]
    swap = results["swap_recovery"]
    assert set(swap) == {"V", "P"} and len(swap["P"]["own"]["PF"]) == len(swap["P"]["steps"])
    md = (tmp_path / "results.md").read_text()
    assert "The proprioceptive pathway swapped at t =" in md
    assert "| replay |" in md
    assert set(results["by_segment"]) == set(CONDITIONS) and "| ers_vision |" in md
    segments = len(results["by_segment"]["ers_vision"]["joint_rmse_deg"])
    assert segments >= 2 and len(results["segment_starts"]) == segments - 1
    assert set(results["segment_starts"][0]) == set(CONDITIONS) and " fresh" in md
    for fig in ("fig2b_joints.png", "fig2c_pca_VS.png", "fig3_ers_vision.png", "fig4_ers_vision.png"):
        assert fig in md and (tmp_path / fig).is_file()
    assert results["ers"]["unoptimised_start"] == {"vision": "carry", "motor": "neutral"}
    dist = results["state_distances"]
    assert set(dist) == set(CONDITIONS) and set(dist["ers_motor"]) == {"VS", "PS", "PF"}
    assert all(d["steps"] > 0 and d["spread"] > 0 for d in dist["ers_vision"].values())
    assert "state_distances" in md and "| entrain_motor |" in md
    assert "unoptimised_start '{vision: carry, motor: neutral}'" in md  # the page's command can be pasted as is
    assert set(results["intention_ablation"]) == {"VF", "VM", "VS", "PF", "PM", "PS"}
    over = results["pca"]["PS"]["silhouette_over_time"]
    assert over["0"] == pytest.approx(results["pca"]["PS"]["silhouette"])  # u^0: Fig. 2c's number
    assert "1" in over and "| none |" in md and "| PS | " in md and "t = 1" in md

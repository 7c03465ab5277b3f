"""The user-facing scripts on a tiny trained run: test.py, ers.py, report.py."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from conftest import ROOT, load_script, tiny_args
from PIL import Image
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from pvmdnn.cli import run_script
from pvmdnn.evaluation import CONDITIONS


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, tiny_data_dir) -> Path:
    tmp = tmp_path_factory.mktemp("scripts")
    cli = load_script("fit").main(
        tiny_args(
            tmp,
            tiny_data_dir,
            *("--trainer.max_epochs", "3", "--test_after_fit", "false"),
            *("--model.init_args.teacher_forcing_epochs", "1"),  # closed loop from epoch 1: a best-*.ckpt
        )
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
    with pytest.raises(FileNotFoundError, match="no such checkpoint"):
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
    with pytest.raises(ValueError, match="LAYER:K"):
        run("--subspace", "VS")
    with pytest.raises(ValueError, match="ers.extensions.subspace"):
        run("--subspace", "VX:2")


def test_report_script_writes_results_and_figures(run_dir, tmp_path):
    import matplotlib.pyplot as plt

    open_before = set(plt.get_fignums())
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
            "--model.init_args.ers.extensions",  # an override of the run's config, as on the LightningCLI
            "{vision: {unoptimised_start: carry}, motor: {unoptimised_start: neutral, subspace: {VS: 2}}}",
        ]
    )
    results = json.loads((tmp_path / "results.json").read_text())
    assert results["ers"]["extensions"]["motor"]["subspace"] == {"VS": 2}  # from the training sequences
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
    assert results["ers"]["extensions"]["vision"] == {"unoptimised_start": "carry"}
    assert results["ers"]["extensions"]["motor"]["unoptimised_start"] == "neutral"
    dist = results["state_distances"]
    assert set(dist) == set(CONDITIONS) and set(dist["ers_motor"]) == {"VS", "PS", "PF"}
    assert all(d["steps"] > 0 and d["spread"] > 0 for d in dist["ers_vision"].values())
    assert "state_distances" in md and "| entrain_motor |" in md
    pasted = "extensions '{vision: {unoptimised_start: carry}, motor: {unoptimised_start: neutral, subspace: {VS: 2}}}'"
    assert pasted in md  # the page's command can be pasted as is
    assert set(results["intention_ablation"]) == {"VF", "VM", "VS", "PF", "PM", "PS"}
    over = results["pca"]["PS"]["silhouette_over_time"]
    assert over["0"] == pytest.approx(results["pca"]["PS"]["silhouette"])  # u^0: Fig. 2c's number
    assert "1" in over and "| none |" in md and "| PS | " in md and "t = 1" in md
    assert set(plt.get_fignums()) <= open_before  # every figure it saved is closed again


# ------------------------------------------------------------------ the newcomer's first hour
def fail(name: str, args: list[str], capsys) -> str:
    """Run scripts/<name>.py's main through the entry wrapper; it must exit 2. Returns its stderr."""
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:
        run_script(load_script(name).main, args)
    assert exit_info.value.code == 2
    return capsys.readouterr().err


def test_user_errors_are_one_line_and_exit_2(run_dir, capsys):
    config = ["--config", str(run_dir / "config.yaml")]
    last = ["--ckpt_path", str(run_dir / "checkpoints" / "last.ckpt")]
    err = fail("test", [*config, "--ckpt_path", str(run_dir / "nope.ckpt")], capsys)
    assert err.strip().splitlines()[-1] == f"error: --ckpt_path {run_dir / 'nope.ckpt'}: no such checkpoint file"
    assert "Traceback" not in err
    # an argument error: one line and a pointer to --help, not the usage block
    err = fail("test", [*config, *last, "--model.init_args.ers.window", "abc"], capsys)
    assert err.strip().splitlines() == [
        "error: model.init_args.ers.window: Expected a <class 'int'>. Got value: abc (see --help)"
    ]
    err = fail("ers", [*config, *last, "--sequence", "x"], capsys)
    assert len(err.strip().splitlines()) == 1 and "--sequence" in err and "see --help" in err
    # a checkpoint of other sizes names what differs
    other = ["--model.init_args.proprio.units", "[9, 6, 4]"]
    err = fail("test", [*config, *last, *other], capsys)
    last_line = err.strip().splitlines()[-1]
    assert last_line.startswith("error: the checkpoint was made by a model of other sizes") and "proprio" in last_line
    # with --traceback the whole story comes first, the same one line last
    err = fail("test", [*config, *last, *other, "--traceback"], capsys)
    assert "Traceback (most recent call last)" in err and err.strip().splitlines()[-1] == last_line


def test_a_negative_learning_rate_is_one_line(tmp_path, tiny_data_dir, capsys):
    args = tiny_args(tmp_path, tiny_data_dir, "--model.init_args.optimizer.init_args.lr", "-0.1")
    err = fail("fit", args, capsys)
    assert err.strip().splitlines()[-1] == "error: Invalid learning rate: -0.1"


def test_help_of_test_and_ers_shows_their_own_keys(capsys):
    with pytest.raises(SystemExit) as exit_info:
        load_script("test").main(["--help"])
    out = capsys.readouterr().out
    assert exit_info.value.code == 0 and "--ckpt_path" in out and "--trainer.max_epochs" in out
    assert "--test_after_fit" not in out
    with pytest.raises(SystemExit):
        load_script("ers").main(["--help"])
    out = capsys.readouterr().out
    assert "required: the run's config.yaml" in out and "required: a checkpoint file, or 'best' / 'last'" in out
    assert "--traceback" in out  # the epilog says how to see the full traceback


def test_ckpt_path_best_and_last_resolve_in_the_run_folder(run_dir, tmp_path):
    best = next((run_dir / "checkpoints").glob("best-*.ckpt"))
    base = ["--config", str(run_dir / "config.yaml"), "--model.init_args.test_conditions", "[entrain_vision]"]
    by_name = load_script("test").main([*base, "--ckpt_path", "best"])
    by_path = load_script("test").main([*base, "--ckpt_path", str(best)])
    assert by_name == by_path
    assert set(load_script("test").main([*base, "--ckpt_path", "last"])) == set(by_name)
    elsewhere = ["--config", str(ROOT / "configs" / "tiny.yaml"), "--trainer.logger.init_args.save_dir", str(tmp_path)]
    with pytest.raises(FileNotFoundError, match=r"--ckpt_path best: no best\*\.ckpt in .*configs/checkpoints"):
        load_script("test").main([*elsewhere, "--ckpt_path", "best"])


def test_test_script_writes_no_new_version_folder(run_dir):
    before = sorted(p.name for p in run_dir.parent.iterdir())
    load_script("test").main(
        [
            "--config",
            str(run_dir / "config.yaml"),
            "--ckpt_path",
            "last",
            "--model.init_args.test_conditions",
            "[entrain_motor]",
        ]
    )
    assert sorted(p.name for p in run_dir.parent.iterdir()) == before


def test_a_nan_recognition_score_comes_with_its_reason(run_dir, capsys):
    args = ["--config", str(run_dir / "config.yaml"), "--ckpt_path", "last"]
    args += ["--model.init_args.test_conditions", "[entrain_vision]", "--model.init_args.ers.window", "40"]
    metrics = load_script("test").main(args)  # every segment of the test sequence is shorter than W = 40
    assert math.isnan(metrics["test/entrain_vision/recognition_acc"])
    out = capsys.readouterr().out
    assert "recognition_acc is nan: segments shorter than the window" in out


def test_ers_script_takes_the_runs_ers_settings(run_dir, tmp_path, capsys):
    """tiny.yaml: ers {window: 4, iterations: 3, lr: 0.1}, test_steps 30; a flag overrides one key."""
    base = ["--config", str(run_dir / "config.yaml"), "--ckpt_path", "last", "--out", str(tmp_path)]
    default = load_script("ers").main(base)
    assert "30 steps, W=4, 3 iterations, lr 0.1" in capsys.readouterr().out
    spelled_out = load_script("ers").main([*base, "--window", "4", "--iterations", "3", "--lr", "0.1"])
    assert spelled_out == default
    other = load_script("ers").main([*base, "--window", "2"])
    assert "30 steps, W=2, 3 iterations, lr 0.1" in capsys.readouterr().out
    assert other["vision_mse"] != default["vision_mse"]


def test_report_writes_into_reports_not_docs(run_dir, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    load_script("report").main(["--run", str(run_dir), "--ckpt_path", "last", "--steps", "6", "--iterations", "1"])
    out_dir = tmp_path / "reports" / run_dir.parent.name / run_dir.name
    results = json.loads((out_dir / "results.json").read_text())
    assert results["ers"]["window"] == 4 and results["ers"]["iterations"] == 1  # the run's W, the flag's iterations
    assert (out_dir / "results.md").is_file() and not (tmp_path / "docs").exists()
    out = capsys.readouterr().out
    assert '"experiment1"' not in out  # no JSON dump on the console
    with pytest.raises(SystemExit):
        load_script("report").main(["--help"])
    assert "reports/<run name>/" in capsys.readouterr().out


def test_report_scores_every_test_sequence_as_trainer_test_does(run_dir, tmp_path):
    """tiny.yaml's test split: 3 draws of one sequence; batch_size 2 makes test batches of 2 and 1."""
    batches = ["--data.init_args.batch_size", "2"]
    metrics = load_script("test").main(["--config", str(run_dir / "config.yaml"), "--ckpt_path", "last", *batches])
    args = ["--run", str(run_dir), "--ckpt_path", "last", "--out", str(tmp_path), *batches]
    results = load_script("report").main(args)
    assert results["ers"]["test_sequences"] == 3 and results["ers"]["diagnostic_sequences"] == 2
    pairs = [(f"test/{c}/{m}", v) for c in CONDITIONS for m, v in results["experiment2"][c].items()]
    pairs += [(f"test/{name}/{m}", v) for name, scores in results["replay"].items() for m, v in scores.items()]
    assert {"test/ers_vision/recognition_acc", "test/replay/joint_rmse_deg"} <= dict(pairs).keys()
    for key, value in pairs:
        assert value == pytest.approx(metrics[key], rel=1e-5, abs=1e-9, nan_ok=True), key
    slow = results["recognition_slow_layers"]["ers_vision"]  # tiny.yaml recognises on V_S + P_S: the same scores
    assert slow == pytest.approx({k: metrics[f"test/ers_vision/{k}"] for k in slow}, nan_ok=True)
    assert "3 test sequences" in (tmp_path / "results.md").read_text()


def test_no_hp_metric_placeholder_in_tensorboard(run_dir):
    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    assert "train/loss" in acc.Tags()["scalars"] and "hp_metric" not in acc.Tags()["scalars"]


def test_trainer_test_needs_no_inference_mode_false(run_dir):
    """ERS in test_step leaves Lightning's inference mode itself: the default Trainer scores the same."""
    base = ["--config", str(run_dir / "config.yaml"), "--ckpt_path", "last"]
    base += ["--model.init_args.test_conditions", "[ers_vision, entrain_motor]", "--model.init_args.test_steps", "12"]
    assert load_script("test").main([*base, "--trainer.inference_mode", "true"]) == load_script("test").main(
        [*base, "--trainer.inference_mode", "false"]
    )

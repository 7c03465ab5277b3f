"""Live imitation (scripts/imitate.py, scripts/imitation_budget.py) on a tiny trained run, and its scores."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from conftest import load_script, tiny_args
from PIL import Image

from datamodules.primitives_datamodule import PrimitivesDataModule
from datamodules.simulation.primitives import ImitationSimulator, PrimitiveConfig, get_simulator, release_simulator
from datamodules.simulation.scene import STAGE_SIZE
from pvmdnn.imitation import lag_score, segments_of
from pvmdnn.lightning_module import PVMDNNModule

pytestmark = pytest.mark.filterwarnings("ignore:ClosedLoopCheckpoint saved no checkpoint")  # 2 epochs: no best
ORDER = ["B-full-full", "L-full-half"]  # two of configs/tiny.yaml's primitives, not its test sequence's order


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, tiny_data_dir) -> Path:
    tmp = tmp_path_factory.mktemp("imitate")
    cli = load_script("fit").main(
        tiny_args(tmp, tiny_data_dir, "--trainer.max_epochs", "2", "--test_after_fit", "false")
    )
    return Path(cli.trainer.logger.log_dir)


@pytest.fixture(scope="module")
def imitation(run_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("imitation_out")
    args = ["--config", str(run_dir / "config.yaml"), "--ckpt_path", "last", "--order", *ORDER]
    args += ["--window", "3", "--iterations", "2", "--out", str(out), "--tensorboard", "--no_progress"]
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        summary = load_script("imitate").main(args)
    return summary, out, printed.getvalue()


def test_imitate_writes_scores_per_run_and_segment(imitation):
    summary, out, printed = imitation
    saved = json.loads((out / "scores.json").read_text())
    assert saved["order"] == ORDER and saved["ers"]["window"] == 3
    assert set(saved["conditions"]) == {"ers", "entrain", "scripted"}
    steps = saved["steps"]
    assert steps == 1 + 2 * 16  # the home frame and two primitives of length 16
    for name, c in saved["conditions"].items():
        assert [s["primitive"] for s in c["segments"]] == ORDER
        assert [s["steps"] for s in c["segments"]] == [[0, 17], [17, 33]]
        assert c["lag_rmse_deg"] <= c["joint_rmse_deg"] + 1e-9  # the best lag is at least as good as lag 0
        assert abs(c["lag_steps"]) <= 10
        for part in ("render", "policy", "physics", "step"):
            lat = c["latency_ms"][part]
            assert 0 < lat["median"] <= lat["p90"] <= lat["max"], (name, part, lat)
        assert c["real_time_factor"] > 0
    for name in ("ers", "entrain"):
        c = saved["conditions"][name]
        assert c["against"] == "scripted imitation"
        assert 0 < c["vision_mse"] < 4  # frames in [-1, 1]
        assert 0 <= c["recognition_acc"] <= 1
        assert all(
            s["recognised"] in ("L-full-half", "R-none-full", "B-full-full", "B-half-half") for s in c["segments"]
        )
    # no budget: every ERS step after t = 0 runs the configured 2 updates; entrainment none
    assert saved["conditions"]["ers"]["iterations"] == {"median": 2.0, "min": 0, "max": 2}
    assert saved["conditions"]["entrain"]["iterations"]["max"] == 0
    assert saved["conditions"]["scripted"]["against"] == "demonstrator (mapped)"
    assert saved["conditions"]["scripted"]["vision_mse"] is None
    assert summary["conditions"]["ers"]["joint_rmse_deg"] == saved["conditions"]["ers"]["joint_rmse_deg"]
    assert "ERS (vision)" in printed and "visual entrainment" in printed and "B-full-full" in printed


def test_the_reference_is_the_training_data_controller(imitation):
    """The scripted run is the controller that made the training data: the same joints, step for step."""
    _, out, _ = imitation
    traj = np.load(out / "trajectories.npz")
    saved = json.loads((out / "scores.json").read_text())
    cfg = PrimitivesDataModule(**yaml.safe_load(Path(saved["config"]).read_text())["data"]["init_args"]).config
    try:
        recorded = get_simulator(cfg).run(traj["plan"].astype(np.float64), cfg)
    finally:
        release_simulator()
    np.testing.assert_allclose(traj["scripted_executed"], recorded["joints"], atol=1e-4)
    np.testing.assert_allclose(traj["frames"], recorded["vision"], atol=1e-6)  # the learner saw the training frames
    # the network's runs saw the same demonstration but moved the learner otherwise
    assert not np.allclose(traj["ers_executed"], traj["scripted_executed"], atol=0.5)


def test_imitate_writes_gifs_plot_and_tensorboard(imitation):
    _, out, _ = imitation
    for name in ("ers", "entrain"):
        gif = Image.open(out / f"{name}.gif")
        assert gif.n_frames == 33
        # learner's view | predicted frame (24 x 32 upscaled to the stage height) | stage view, under a caption
        assert gif.size == (2 * 32 * STAGE_SIZE[0] // 24 + STAGE_SIZE[1], STAGE_SIZE[0] + 18)
    assert Image.open(out / "joints.png").size[0] > 800
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(out / "tensorboard"), size_guidance={"scalars": 0, "images": 0})
    acc.Reload()
    assert len(acc.Scalars("imitation/ers/left_elbow_deg")) == 33
    assert {"imitation/joints", "imitation/ers/frames"} <= set(acc.Tags()["images"])


def test_executed_angles_follow_the_servo_targets_through_the_physics():
    """A step of the elbow target is reached only after the servo settles, never written at once."""
    cfg = PrimitiveConfig(length=16, cycles=1.5, onset=1, rest=4, ramp=2, delay=3, control_dt=0.1)
    sim = ImitationSimulator(cfg)
    try:
        home = np.full((40, 2), cfg.home_angle)
        sim.begin(home, cfg)
        target = np.array([100.0, cfg.home_angle])
        angles = [sim.scene.angles("learner")]
        for k in range(30):
            sim.advance(k, target)
            angles.append(sim.scene.angles("learner"))
    finally:
        sim.close()
    angles = np.array(angles)
    assert angles[0, 0] == pytest.approx(60.0)
    assert 61.0 < angles[1, 0] < 99.0  # one control period: on its way, not there
    assert angles[1, 0] < angles[2, 0]  # still moving towards the target
    assert abs(angles[-1, 0] - 100.0) < 1.0  # settled after 3 s
    assert np.abs(angles[:, 1] - 60.0).max() < 1.0  # the other elbow holds its target


def test_executed_angles_lag_the_targets(imitation):
    """In every run the servos approach the target held over a control period without reaching it at once."""
    _, out, _ = imitation
    traj = np.load(out / "trajectories.npz")
    for name in ("ers", "entrain", "scripted"):
        executed, targets = traj[f"{name}_executed"], traj[f"{name}_targets"]  # (T, 2), (T-1, 2): k -> k+1
        assert targets.shape == (executed.shape[0] - 1, 2)
        before, after = np.abs(targets - executed[:-1]), np.abs(targets - executed[1:])
        moving = before > 1e-3  # (the scripted learner rests at home while the demonstrator does)
        assert moving.mean() > 0.5 and np.all(after[moving] > 1e-6), name  # never there at once: no angle is written
        assert np.mean(after < before) > 0.7, name  # but nearer it after the period than before, mostly
        assert after.mean() < 0.6 * before.mean(), name


def test_mismatched_checkpoint_gives_one_clear_line(run_dir, tmp_path):
    config = yaml.safe_load((run_dir / "config.yaml").read_text())
    config["data"]["init_args"]["image_height"] = 20  # a scene rendering 20 x 32 frames
    other = tmp_path / "config.yaml"
    other.write_text(yaml.safe_dump(config))
    ckpt = run_dir / "checkpoints" / "last.ckpt"
    with pytest.raises(SystemExit) as err:
        load_script("imitate").main(["--config", str(other), "--ckpt_path", str(ckpt), "--no_progress"])
    message = str(err.value)
    assert "\n" not in message and "24x32 frames" in message and "20x32 frames" in message, message
    # a network of three joints in the two-elbow scene
    model = PVMDNNModule(image_size=(24, 32), num_joints=3, softmax_units=10, num_sequences=4)
    three = tmp_path / "three.ckpt"
    torch.save({"state_dict": model.state_dict(), "hyper_parameters": dict(model.hparams)}, three)
    with pytest.raises(SystemExit, match=r"^\S+three.ckpt: .* 3 joints x 10 softmax units.* 2 elbow joints"):
        load_script("imitate").main(["--config", str(run_dir / "config.yaml"), "--ckpt_path", str(three)])
    with pytest.raises(SystemExit, match=r"^--ckpt_path best: no best\*\.ckpt in \S+/checkpoints$"):
        load_script("imitate").main(["--config", str(other), "--ckpt_path", "best"])


def test_budget_table(run_dir, tmp_path):
    args = ["--config", str(run_dir / "config.yaml"), "--ckpt_path", "last", "--order", "B-half-half"]
    args += ["--window", "3", "--iterations", "4", "--budgets", "1", "none", "--out", str(tmp_path), "--no_progress"]
    summary = load_script("imitation_budget").main(args)
    runs = summary["runs"]
    assert [(r["condition"], r["budget_ms"]) for r in runs] == [
        ("scripted", None),
        ("entrain", None),
        ("ers", 1.0),
        ("ers", None),
    ]
    budgeted, plain = runs[2]["scores"]["iterations"], runs[3]["scores"]["iterations"]
    assert plain == {"median": 4.0, "min": 0, "max": 4}
    assert 1 <= budgeted["median"] <= 4  # at least one update whatever the budget
    table = (tmp_path / "budget_table.md").read_text()
    assert table.count("\n| ERS (vision) |") == 2 and "| 1 |" in table and "| none |" in table


def test_lag_score_finds_the_shift():
    t = np.arange(60)
    reference = np.stack([60 + 30 * np.sin(t / 4), 60 + 20 * np.cos(t / 5)], 1)
    late = np.concatenate([np.repeat(reference[:1], 3, 0), reference[:-3]])  # trails by 3 steps
    score = lag_score(late, reference, max_lag=6)
    assert score.lag_steps == 3 and score.lag_rmse_deg < 1e-9 < score.rmse_deg
    early = np.concatenate([reference[2:], np.repeat(reference[-1:], 2, 0)])
    assert lag_score(early, reference, 10, 50, max_lag=6).lag_steps == -2
    assert segments_of(np.array([2, 2, 2, 0, 0, 2])) == [(0, 3), (3, 5), (5, 6)]

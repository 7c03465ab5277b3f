"""pvmdnn-evaluate (scripts/evaluate.py) on a tiny trained run: its rows are trainer.test's scores, and it resumes."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import pytest
from conftest import load_script, tiny_args

from pvmdnn import scoring
from pvmdnn.commands import evaluate
from pvmdnn.ers import ERSConfig
from pvmdnn.evaluation import CONDITIONS, METRICS

ERS = "{window: 4, iterations: 3, lr: 0.1, extensions: {motor: {layers: [VS, PF, PM, PS], start_intentions: true}}}"
# the paper's ERS at the run's window, iterations and lr (the run's config is merged with it: say every key)
PLAIN = "{window: 4, iterations: 3, lr: 0.1, extensions: null}"
RECOGNITION = "{vision: [VS, PS], motor: [PF, PM, PS]}"


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, tiny_data_dir) -> Path:
    tmp = tmp_path_factory.mktemp("evaluate")
    extra = ["--trainer.max_epochs", "3", "--test_after_fit", "false", "--model.init_args.ers", ERS]
    cli = load_script("fit").main(
        tiny_args(tmp, tiny_data_dir, *extra, "--model.init_args.recognition_layers", RECOGNITION)
    )
    return Path(cli.trainer.logger.log_dir)


@pytest.fixture(scope="module")
def first(run_dir, tmp_path_factory) -> tuple[Path, list[dict]]:
    """The ablation on test draw 1."""
    out = tmp_path_factory.mktemp("results") / "ablation.json"
    records = evaluate.main(
        ["--run", str(run_dir), "--ckpt", "last", "--draws", "1", "--out", str(out), "--no-progress"]
    )
    return out, records


def trainer_test(run_dir: Path, *extra: str) -> dict[str, float]:
    """scripts/test.py (trainer.test) of the run's last checkpoint on test draw 1 alone."""
    args = ["--config", str(run_dir / "config.yaml"), "--ckpt_path", str(run_dir / "checkpoints" / "last.ckpt")]
    args += ["--trainer.logger", "false", "--data.init_args.test_seeds", "[1]", *extra]
    return {k: float(v) for k, v in load_script("test").main(args).items()}


def test_the_ablation_rows_are_the_plain_ers_each_extension_alone_and_all(first):
    _, records = first
    rows = {r["row"]: r["settings"] for r in records}
    assert list(rows) == [
        evaluate.PLAIN,
        "paper + layers",
        "paper + start_intentions",
        "paper + recognition_layers",
        evaluate.FULL,
    ]
    plain = rows[evaluate.PLAIN]
    assert plain["ers"] == json.loads(json.dumps(dataclasses.asdict(ERSConfig(window=4, iterations=3, lr=0.1))))
    assert plain["recognition_layers"] == ["VS", "PS"]
    full = ERSConfig.from_mapping(rows[evaluate.FULL]["ers"]).extensions_mapping()
    assert full == {"motor": {"layers": ["VS", "PF", "PM", "PS"], "start_intentions": True}}
    for name in ("layers", "start_intentions"):  # the paper's ERS plus one extension, as the run sets it
        row = rows[f"paper + {name}"]["ers"]
        assert {k: v for k, v in row.items() if k != "extensions"} == {
            k: v for k, v in plain["ers"].items() if k != "extensions"
        }
        assert ERSConfig.from_mapping(row).extensions_mapping() == {"motor": {name: full["motor"][name]}}
    assert rows["paper + recognition_layers"]["ers"] == plain["ers"]
    assert rows["paper + recognition_layers"]["recognition_layers"] == json.loads(json.dumps(eval_layers()))


def test_the_leave_one_out_rows_are_the_run_s_ers_without_each_extension(run_dir):
    model, _, _ = evaluate.load_run(run_dir, "last", [])
    rows = evaluate.GRIDS["leave_one_out"](model)
    assert list(rows) == [
        evaluate.FULL,
        "run's without layers",
        "run's without start_intentions",
        "run's without recognition_layers",
        evaluate.PLAIN,
    ]
    settings = {name: evaluate.row_settings(model, row) for name, row in rows.items()}
    full, full_layers = settings[evaluate.FULL]
    assert full.extensions_mapping() == {"motor": {"layers": ["VS", "PF", "PM", "PS"], "start_intentions": True}}
    assert settings["run's without layers"][0].extensions_mapping() == {"motor": {"start_intentions": True}}
    assert settings["run's without start_intentions"][0].extensions_mapping() == {
        "motor": {"layers": ["VS", "PF", "PM", "PS"]}
    }
    without_layers, recognition = settings["run's without recognition_layers"]
    assert without_layers.resolved() == full.resolved() and recognition == ["VS", "PS"] and full_layers == eval_layers()
    for name, (config, _) in settings.items():  # the paper's window, iterations and lr in every row
        assert (config.window, config.iterations, config.lr) == (4, 3, 0.1), name
    assert settings[evaluate.PLAIN][0].extensions is None


def test_a_record_of_the_flat_ers_layout_still_matches_its_settings():
    """Records written before ERSConfig had its extensions object are not scored again on resume."""
    flat = {"window": 4, "iterations": 3, "lr": 0.1, "layers": {"motor": ["VS", "PF", "PM", "PS"]}}
    config = ERSConfig(window=4, iterations=3, lr=0.1, extensions={"motor": {"layers": ["VS", "PF", "PM", "PS"]}})
    old = {"ers": flat, "steps": 6}
    new = evaluate._plain({"ers": dataclasses.asdict(config), "steps": 6})
    assert old != new and evaluate.comparable(old) == evaluate.comparable(new)
    other = evaluate._plain({"ers": dataclasses.asdict(config.replace(window=5)), "steps": 6})
    assert evaluate.comparable(other) != evaluate.comparable(old)


def eval_layers() -> dict:
    return {"vision": ["VS", "PS"], "motor": ["PF", "PM", "PS"]}


def test_rows_equal_trainer_test_for_the_same_settings(first, run_dir, tmp_path, monkeypatch):
    out, records = first
    monkeypatch.chdir(tmp_path)  # scripts/test.py without a logger writes nothing, wherever it runs
    by_row = {r["row"]: r for r in records}
    full = trainer_test(run_dir)
    plain = trainer_test(
        run_dir, "--model.init_args.ers", PLAIN, "--model.init_args.recognition_layers", "[VS, PS]"
    )  # fmt: skip
    for row, metrics in ((evaluate.FULL, full), (evaluate.PLAIN, plain)):
        scores = by_row[row]["scores"]
        for condition in CONDITIONS:
            for metric in METRICS:
                assert scores[condition][metric] == pytest.approx(
                    metrics[f"test/{condition}/{metric}"], rel=1e-5, nan_ok=True
                ), (row, condition, metric)
    assert full["test/ers_motor/vision_mse"] != pytest.approx(plain["test/ers_motor/vision_mse"], rel=1e-4)
    # the table's cross-modal ratios are trainer.test's ERS error over its entrainment error
    ratio = full["test/ers_vision/joint_rmse_deg"] / full["test/entrain_vision/joint_rmse_deg"]
    frames = full["test/ers_motor/vision_mse"] / full["test/entrain_motor/vision_mse"]
    table = out.with_suffix(".md").read_text()
    line, scores_line = [x for x in table.splitlines() if x.startswith(f"| {evaluate.FULL} |")]  # ratios, scores
    cells = [c.strip() for c in line.strip("|").split("|")]
    assert cells[1:4] == ["1", f"{ratio:.3f}", f"{frames:.3f}"]
    cells = [c.strip() for c in scores_line.strip("|").split("|")]
    assert cells[1:3] == [
        f"{full['test/ers_vision/joint_rmse_deg']:.2f}°",
        f"{full['test/entrain_vision/joint_rmse_deg']:.2f}°",
    ]


def test_a_resumed_evaluation_computes_only_the_missing_rows(first, run_dir, tmp_path, monkeypatch):
    done, before = first
    out = tmp_path / "ablation.json"
    shutil.copy(done, out)
    calls = []
    original = scoring.ers_scores

    def counted(network, codec, batch, *args, **kwargs):
        calls.append(int(batch["vision"].shape[0]))
        return original(network, codec, batch, *args, **kwargs)

    monkeypatch.setattr(scoring, "ers_scores", counted)
    args = ["--run", str(run_dir), "--ckpt", "last", "--out", str(out), "--no-progress"]
    records = evaluate.main([*args, "--draws", "1,2"])
    assert len(calls) == len(before)  # one per row, for draw 2 only
    kept = [r for r in records if r["draw"] == 1]
    assert kept == before  # the finished rows as they were, timing fields included
    assert [r["row"] for r in records if r["draw"] == 2] == [r["row"] for r in before]
    assert all(
        r["seconds"] > 0 and r["finished"] > max(b["finished"] for b in before) for r in records if r["draw"] == 2
    )
    saved, mtime = out.read_bytes(), out.stat().st_mtime_ns
    calls.clear()
    again = evaluate.main([*args, "--draws", "1,2"])
    assert calls == [] and again == records
    assert out.read_bytes() == saved and out.stat().st_mtime_ns == mtime
    # the table gives mean (min-max) over the two draws
    line = [x for x in out.with_suffix(".md").read_text().splitlines() if x.startswith(f"| {evaluate.PLAIN} |")][0]
    values = [r["ratios"]["vision_to_joints"] for r in records if r["row"] == evaluate.PLAIN]
    assert f"{sum(values) / 2:.3f} ({min(values):.3f}–{max(values):.3f})" in line


def test_a_run_retrained_in_the_same_folder_is_scored_again(first, run_dir, tmp_path, monkeypatch):
    """Records carry a digest of the weights: new weights under the same checkpoint path are not taken as done."""
    import torch

    done, before = first
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    out = tmp_path / "ablation.json"
    out.write_text(done.read_text().replace(str(run_dir), str(copy)))  # the records, as if made in the copy
    records = json.loads(out.read_text())["records"]
    calls = []
    original = scoring.ers_scores

    def counted(*args, **kwargs):
        calls.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(scoring, "ers_scores", counted)
    args = ["--run", str(copy), "--ckpt", "last", "--draws", "1", "--out", str(out), "--no-progress"]
    assert evaluate.main(args) == records and calls == []  # the same weights: nothing to do
    ckpt = copy / "checkpoints" / "last.ckpt"
    state = torch.load(ckpt, map_location="cpu", weights_only=False)
    name = next(k for k, v in state["state_dict"].items() if v.is_floating_point())
    state["state_dict"][name] = state["state_dict"][name] + 0.01  # "retrained": other weights, the same file
    torch.save(state, ckpt)
    again = evaluate.main(args)
    assert len(calls) == len(before)
    assert {r["settings"]["weights"] for r in again}.isdisjoint({r["settings"]["weights"] for r in before})


def test_the_weights_digest_follows_the_values_not_the_object():
    import torch

    from pvmdnn.checkpointing import weights_digest

    a, b = torch.nn.Linear(3, 2), torch.nn.Linear(3, 2)
    assert weights_digest(a) != weights_digest(b)
    b.load_state_dict(a.state_dict())
    assert weights_digest(a) == weights_digest(b)
    with torch.no_grad():
        b.bias[0] += 1e-6
    assert weights_digest(a) != weights_digest(b)
    before = weights_digest(a)
    assert weights_digest(a.double()) != before  # the same values in another dtype are other weights


def test_runs_mode_compares_trainings_on_the_plain_and_the_full_rows(run_dir, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(run_dir, copy)
    out = tmp_path / "runs.json"
    records = evaluate.main(
        ["--runs", str(run_dir), str(copy), "--ckpt", "last", "--draws", "2", "--out", str(out), "--no-progress"]
    )
    assert [(Path(r["run"]), r["row"]) for r in records] == [
        (run_dir, evaluate.PLAIN),
        (run_dir, evaluate.FULL),
        (copy, evaluate.PLAIN),
        (copy, evaluate.FULL),
    ]
    assert records[0]["scores"] == records[2]["scores"] and records[1]["scores"] == records[3]["scores"]
    table = out.with_suffix(".md").read_text()
    assert table.splitlines()[0].startswith("| run | ERS | draws |") and str(copy) in table


def test_ers_from_scores_a_run_under_another_config_s_ers(run_dir, tmp_path):
    """A copy of the run whose config has the paper's ERS, scored --ers_from the run: the run's own rows."""
    import yaml

    copy = tmp_path / "paper_ers"
    shutil.copytree(run_dir, copy)
    config = yaml.safe_load((run_dir / "config.yaml").read_text())
    config["model"]["init_args"]["ers"] = None  # the paper's W = 30, 50 iterations
    config["model"]["init_args"].pop("recognition_layers", None)
    (copy / "config.yaml").write_text(yaml.safe_dump(config, sort_keys=False))
    args = ["--ckpt", "last", "--draws", "2", "--rows", evaluate.FULL, "--no-progress"]
    own = evaluate.main(["--run", str(run_dir), *args, "--out", str(tmp_path / "own.json")])
    plain = evaluate.load_run(copy, "last", [])[0]
    assert plain.ers_config.window == 30 and plain.ers_config.extensions is None  # what the copy alone would run
    borrowed = evaluate.main(["--run", str(copy), *args, "--ers_from", str(run_dir), "--out", str(tmp_path / "b.json")])
    assert borrowed[0]["settings"]["ers"] == own[0]["settings"]["ers"]
    assert borrowed[0]["settings"]["recognition_layers"] == own[0]["settings"]["recognition_layers"]
    assert own[0]["settings"]["recognition_layers"] == yaml.safe_load(RECOGNITION)
    assert borrowed[0]["scores"] == own[0]["scores"]
    with pytest.raises(SystemExit, match=r"--ers_from \S+nope.yaml: no such file"):
        evaluate.main(["--run", str(copy), *args, "--ers_from", str(tmp_path / "nope.yaml")])


def test_bad_arguments_are_refused(run_dir, tmp_path):
    with pytest.raises(SystemExit, match="draws"):
        evaluate.main(["--run", str(run_dir), "--ckpt", "last", "--draws", "9", "--out", str(tmp_path / "x.json")])
    with pytest.raises(FileNotFoundError, match=r"^--ckpt best: no best\*\.ckpt in \S+/checkpoints$"):
        evaluate.main(["--run", str(run_dir), "--out", str(tmp_path / "x.json")])  # 3 teacher-forced epochs: no best
    with pytest.raises(SystemExit, match="config.yaml"):
        evaluate.main(["--run", str(tmp_path), "--out", str(tmp_path / "x.json")])


def test_a_run_config_of_an_earlier_version_is_read_with_val_seed(tmp_path):
    import yaml

    (tmp_path / "config.yaml").write_text(yaml.safe_dump({"data": {"init_args": {"seed": 0, "length": 16}}}))
    fixed = evaluate.run_config(tmp_path)
    assert fixed != tmp_path / "config.yaml"  # the run's own file is left as it is
    assert yaml.safe_load(fixed.read_text())["data"]["init_args"] == {"val_seed": 0, "length": 16}
    assert "seed" in yaml.safe_load((tmp_path / "config.yaml").read_text())["data"]["init_args"]


def test_a_run_folder_with_the_removed_aids_at_zero_still_loads(run_dir, tmp_path):
    """A config.yaml of an earlier version has fast_reset: 0.0, sequence_chain: 0.0: dropped; non-zero: refused."""
    import yaml

    old = tmp_path / "old"
    shutil.copytree(run_dir, old)
    config = yaml.safe_load((run_dir / "config.yaml").read_text())
    config["model"]["init_args"] |= {"fast_reset": 0.0, "sequence_chain": 0.0}
    (old / "config.yaml").write_text(yaml.safe_dump(config, sort_keys=False))
    model, _, path = evaluate.load_run(old, "last", [])
    assert path == old / "checkpoints" / "last.ckpt" and "fast_reset" not in model.hparams
    config["model"]["init_args"]["sequence_chain"] = 0.5
    (old / "config.yaml").write_text(yaml.safe_dump(config, sort_keys=False))
    with pytest.raises(SystemExit, match=r"model.sequence_chain = 0.5: these training aids were removed"):
        evaluate.run_config(old)


def test_rows_scores_only_the_named_rows_and_refuses_unknown_ones(run_dir, tmp_path):
    out = tmp_path / "conv.json"
    args = ["--run", str(run_dir), "--ckpt", "last", "--grid", "convergence", "--draws", "2", "--out", str(out)]
    records = evaluate.main([*args, "--no-progress", "--rows", "stop at 5 %"])
    assert [r["row"] for r in records] == ["stop at 5 %"]
    assert records[0]["settings"]["ers"]["extensions"]["stop_improvement"] == 0.05
    with pytest.raises(SystemExit, match=r"--rows \['nope'\]: the convergence grid's rows are"):
        evaluate.main([*args, "--rows", "nope"])


def test_the_iteration_grids_set_the_window_the_cap_and_the_criterion(run_dir):
    model = evaluate.load_run(run_dir, "last", [])[0]
    rows = {name: evaluate.row_settings(model, row)[0] for name, row in evaluate.GRIDS["iterations"].items()}
    assert {c.window for c in rows.values()} == {30}
    assert rows["W = 30, 50 iterations"].iterations == 50 and not rows["W = 30, 50 iterations"].stops_early
    stop = rows["W = 30, ≤ 50, stop at 5 %"]
    assert stop.iterations == 50 and stop.stop_improvement_for("vision") == stop.stop_improvement_for("motor") == 0.05
    half = evaluate.row_settings(model, evaluate.GRIDS["convergence"]["half the iterations, fixed"])[0]
    assert half.iterations == max(1, round(model.ers_config.iterations / 2))

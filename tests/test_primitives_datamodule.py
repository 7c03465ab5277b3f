"""PrimitivesDataModule: simulate once, cache by config hash, detect and regenerate bad caches."""

from __future__ import annotations

import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from datamodules.primitives_datamodule import PrimitivesDataModule  # noqa: E402
from datamodules.sequences import DataFileError, load_sequences  # noqa: E402

NAMES = ["L-full-none", "R-half-full", "B-full-half"]
KW = dict(
    length=12,
    cycles=1.5,
    onset=1,
    rest=3,
    ramp=2,
    delay=3,
    control_dt=0.1,
    primitives=NAMES,
    num_test_sequences=1,
    test_segments=3,
    isolate_renderer=False,
)


def make(data_dir, **kw) -> PrimitivesDataModule:
    return PrimitivesDataModule(data_dir=str(data_dir), **{**KW, **kw})


@pytest.fixture(scope="module")
def cached(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    dm = make(root)
    dm.prepare_data()
    return root, dm


def test_prepare_simulates_and_loads(cached):
    root, dm = cached
    assert dm.simulated
    assert dm.cache_dir == root / dm.cache_key and len(dm.cache_key) == 12
    for name in ("train.npz", "train.json", "val_ers.npz", "val_ers.json", "test.npz", "test.json"):
        assert (dm.cache_dir / name).is_file()
    side = json.loads((dm.cache_dir / "train.json").read_text())
    assert side["cache_key"] == dm.cache_key and side["seeds"] == []
    assert json.loads((dm.cache_dir / "test.json").read_text())["seeds"] == [1, 2, 3]
    assert side["config"]["primitives"] == NAMES and side["config"]["length"] == 12
    dm.setup()
    assert dm.image_size == (48, 64) and dm.num_joints == 2 and dm.softmax_units == 10
    assert dm.num_sequences == 3
    assert dm.sequence_info == {"names": NAMES, "gesture": ["left", "right", "both"]}
    batch = next(iter(dm.train_dataloader()))
    assert batch["vision"].shape == (3, 13, 48, 64) and batch["motor"].shape == (3, 13, 2, 10)
    assert dm.val_path == dm.train_path
    test = next(iter(dm.test_dataloader()))
    assert test["vision"].shape == (3, 1 + 3 * 12, 48, 64)  # one sequence in each of the 3 test draws
    assert sorted(set(test["labels"][0].tolist())) == [0, 1, 2]
    val = next(iter(dm.val_ers_dataloader()))
    assert val["vision"].shape == (1, 1 + 3 * 12, 48, 64)


def test_cache_reused(cached):
    root, dm = cached
    mtimes = {p: p.stat().st_mtime_ns for p in dm.cache_dir.iterdir()}
    again = make(root)
    again.prepare_data()
    assert not again.simulated
    assert again.cache_dir == dm.cache_dir
    assert {p: p.stat().st_mtime_ns for p in dm.cache_dir.iterdir()} == mtimes
    np.testing.assert_array_equal(again.train_data.vision, dm.train_data.vision)


def test_changed_parameter_changes_cache(cached):
    root, dm = cached
    assert make(root, val_seed=4).cache_dir != dm.cache_dir
    assert make(root, test_seeds=[1, 2]).cache_dir != dm.cache_dir
    assert make(root, noise_std=1.0).cache_dir != dm.cache_dir
    assert make(root, home_angle=60).cache_dir == dm.cache_dir  # 60 == 60.0
    assert make(root, num_workers=2, batch_size=1).cache_dir == dm.cache_dir  # loader args do not count


@pytest.mark.parametrize("damage", ["truncate", "garbage", "sidecar"])
def test_bad_cache_detected_and_regenerated(tmp_path, cached, damage):
    _, good = cached
    dm = make(tmp_path)
    dm.prepare_data()
    train = dm.cache_dir / "train.npz"
    if damage == "truncate":
        data = train.read_bytes()
        train.write_bytes(data[: len(data) // 2])
    elif damage == "garbage":
        with open(train, "r+b") as f:
            f.seek(train.stat().st_size // 3)
            f.write(b"\xff" * 4096)
    else:
        (dm.cache_dir / "train.json").write_text("{not json")
    if damage != "sidecar":
        with pytest.raises(DataFileError, match="train.npz"):
            load_sequences(train)
    assert dm.cache_problem() is not None
    fresh = make(tmp_path)
    fresh.prepare_data()
    assert fresh.simulated
    assert fresh.cache_problem() is None
    np.testing.assert_array_equal(load_sequences(train).vision, good.train_data.vision)


def test_paths_without_prepare_simulate_on_first_use(tmp_path):
    dm = make(tmp_path, num_test_sequences=0, primitives=["B-half-half"])
    assert dm.num_sequences == 1  # _paths() simulated the missing cache
    assert dm.simulated and dm.test_path is None and dm.val_ers_path is None
    with pytest.raises(ValueError, match="test_path"):
        dm.setup("test")


def test_simulate_script(tmp_path):
    import yaml

    from scripts.simulate import data_args_from_yaml, main

    cfg = tmp_path / "x.yaml"
    cfg.write_text(
        yaml.safe_dump(
            {
                "data": {
                    "class_path": "datamodules.PrimitivesDataModule",
                    "init_args": {**KW, "data_dir": str(tmp_path / "data")},
                }
            }
        )
    )
    assert data_args_from_yaml(cfg)["length"] == 12
    out = main(
        [
            "--config",
            str(cfg),
            "--primitives",
            "[L-full-none, B-full-half]",
            "--frames",
            "3",
            "--out",
            str(tmp_path / "pics"),
        ]
    )
    assert out["contact_sheet"].is_file() and out["test_sheet"].is_file()
    assert sorted(p.name for p in out["gifs"]) == ["B-full-half.gif", "L-full-none.gif"]
    bad = tmp_path / "bad.yaml"
    bad.write_text("data:\n  init_args:\n    lenght: 3\n")
    with pytest.raises(ValueError, match="lenght"):
        data_args_from_yaml(bad)


def test_isolated_renderer_matches_in_process(tmp_path, cached):
    _, good = cached
    dm = make(tmp_path, isolate_renderer=True)
    dm.prepare_data()
    assert dm.simulated
    np.testing.assert_array_equal(dm.train_data.vision, good.train_data.vision)
    np.testing.assert_array_equal(dm.train_data.joints, good.train_data.joints)

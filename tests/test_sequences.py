"""The .npz layout: loading, validation errors that name the file and key, atomic writes."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import smooth_sequences

from datamodules import DataFileError, SequenceDataModule, load_sequences, save_sequences


@pytest.fixture
def good(tmp_path):
    vision, motor, joints = smooth_sequences(3, 6, (12, 16))
    arrays = {
        "vision": vision,
        "motor": motor,
        "joints": joints,
        "names": np.array(["a", "b", "c"]),
        "gesture": np.array(["left", "right", "both"]),
    }
    return tmp_path, arrays


def test_round_trip_and_sizes(good):
    tmp, arrays = good
    path = save_sequences(tmp / "d.npz", sidecar={"seed": 1}, **arrays)
    data = load_sequences(path)
    assert (data.num_sequences, data.length, data.image_size, data.num_joints, data.softmax_units) == (
        3,
        6,
        (12, 16),
        2,
        10,
    )
    np.testing.assert_array_equal(data.idxd, [0, 1, 2])
    assert data.names == ["a", "b", "c"] and data.gesture == ["left", "right", "both"]
    assert (tmp / "d.json").read_text().strip().startswith("{")
    assert not list(tmp.glob(".*tmp"))  # no temporary files left behind


def _write(tmp, **arrays):
    path = tmp / "bad.npz"
    np.savez(path, **arrays)
    return path


@pytest.mark.parametrize(
    ("mutate", "key", "match"),
    [
        (lambda a: a.pop("motor"), "motor", "missing required key"),
        (lambda a: a.update(vision=a["vision"][0]), "vision", "expected rank 4"),
        (lambda a: a.update(motor=a["motor"][..., 0]), "motor", "expected rank 4"),
        (lambda a: a.update(vision=a["vision"] * 3), "vision", r"must lie in \[-1, 1\]"),
        (lambda a: a.update(motor=a["motor"] * 0.5), "motor", "sum to 1"),
        (lambda a: a["vision"].__setitem__((0, 1, 2, 3), np.nan), "vision", "NaN"),
        (lambda a: a["motor"].__setitem__((0, 1, 0, 3), np.inf), "motor", "NaN"),
        (lambda a: a.update(motor=a["motor"][:, :4]), "motor", r"leading shape"),
        (lambda a: a.update(joints=a["joints"][:, :, :1]), "joints", "expected shape"),
        (lambda a: a.update(idxd=np.array([0, 1])), "idxd", "non-negative integers"),
        (lambda a: a.update(vision=a["vision"].astype(np.int8)), "vision", "float array"),
    ],
)
def test_bad_content_names_file_and_key(good, mutate, key, match):
    tmp, arrays = good
    mutate(arrays)
    path = _write(tmp, **arrays)
    with pytest.raises(DataFileError, match=match) as err:
        load_sequences(path)
    assert str(path) in str(err.value) and f"'{key}'" in str(err.value)


def test_missing_not_npz_and_truncated_files(good):
    tmp, arrays = good
    with pytest.raises(DataFileError, match="file not found"):
        load_sequences(tmp / "nope.npz")
    text = tmp / "text.npz"
    text.write_text("hello")
    with pytest.raises(DataFileError, match="not a readable .npz"):
        load_sequences(text)
    path = save_sequences(tmp / "full.npz", **arrays)
    blob = path.read_bytes()
    path.write_bytes(blob[: len(blob) // 2])
    with pytest.raises(DataFileError, match="truncated or corrupt"):
        load_sequences(path)


def test_sizes_the_model_was_built_for(good):
    tmp, arrays = good
    path = save_sequences(tmp / "d.npz", **arrays)
    with pytest.raises(DataFileError, match=r"model expects \(48, 64\)"):
        load_sequences(path, image_size=(48, 64))
    with pytest.raises(DataFileError, match="expected 3"):
        load_sequences(path, num_joints=3)
    with pytest.raises(DataFileError, match="softmax units per joint, expected 8"):
        load_sequences(path, softmax_units=8)


def test_datamodule_batches_all_sequences_and_checks_val_against_train(good):
    tmp, arrays = good
    train = save_sequences(tmp / "train.npz", **arrays)
    small = dict(arrays, vision=arrays["vision"][:, :, :10])
    other = save_sequences(tmp / "other.npz", **small)
    dm = SequenceDataModule(train_path=str(train), val_path=str(other))
    assert (dm.image_size, dm.num_joints, dm.softmax_units, dm.num_sequences) == ((12, 16), 2, 10, 3)
    batch = next(iter(dm.train_dataloader()))
    assert batch["vision"].shape == (3, 6, 12, 16) and batch["motor"].shape == (3, 6, 2, 10)
    torch.testing.assert_close(batch["joints"], torch.from_numpy(arrays["joints"]))
    with pytest.raises(DataFileError, match=str(other)):
        dm.setup("fit")
    with pytest.raises(ValueError, match="test_path is not set"):
        dm.setup("test")
    with pytest.raises(ValueError, match="batch_size"):
        SequenceDataModule(train_path=str(train), batch_size=0)

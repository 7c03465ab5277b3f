"""The softmax codec read from the codes: the fitted width, the refusals, and files that store their codec."""

from __future__ import annotations

import numpy as np
import pytest

from datamodules import DataFileError, SequenceDataModule, load_sequences, save_sequences
from pvmdnn.codec import CodecFitError, SoftmaxCodec, fit_codec


def authors_codes(sigma: float, low: float = 0.0, high: float = 120.0, units: int = 10, seed: int = 0):
    """Angles over the whole range (edges included) and their codes written as the release writes them
    (``%.6f``: rounded to 6 decimals, so most far units are exactly 0)."""
    rng = np.random.default_rng(seed)
    angles = rng.uniform(low, high, size=(6, 40, 2))
    angles[0, :3] = [[low, high], [low + 0.5, high - 0.5], [(low + high) / 2, low]]
    y = SoftmaxCodec(low, high, units, sigma).encode(angles).astype(np.float64)
    return angles, np.round(y, 6)


@pytest.mark.parametrize(
    ("sigma", "low", "high", "units"),
    [(7.0, 0.0, 120.0, 10), (120.0 / 9, 0.0, 120.0, 10), (5.0, -30.0, 90.0, 8), (20.0, 10.0, 170.0, 12)],
)
def test_fitted_width_recovers_sigma(sigma, low, high, units):
    _, codes = authors_codes(sigma, low, high, units)
    fit = fit_codec(codes, low, high)
    assert abs(fit.codec.width - sigma) < 0.01 * sigma, fit.describe()
    assert (fit.codec.low, fit.codec.high, fit.codec.units) == (low, high, units)
    assert fit.residual < 1e-2 and fit.peak_outside == 0.0


def test_fitted_codec_decodes_the_authors_codes_within_a_tenth_of_a_degree():
    angles, codes = authors_codes(7.07)
    fitted = fit_codec(codes).codec
    assert np.abs(fitted.decode(codes) - angles).max() < 0.1
    # the reference spacing the loader used to assume is far off at the edges
    assert np.abs(SoftmaxCodec().decode(codes) - angles).max() > 5.0


@pytest.mark.parametrize(
    ("codes", "match"),
    [
        (np.random.default_rng(0).dirichlet(np.ones(10), size=(4, 20, 2)), "not quadratic"),
        (np.eye(10)[np.random.default_rng(1).integers(0, 10, size=(4, 20, 2))], "one-hot or too sharp"),
        (np.exp(np.linspace(0, 3, 10))[None] / np.exp(np.linspace(0, 3, 10)).sum() * np.ones((5, 1)), "not concave"),
    ],
)
def test_non_gaussian_codes_are_refused(codes, match):
    with pytest.raises(CodecFitError, match=match):
        fit_codec(codes)


def _file(tmp, name, codes, codec=None, **extra):
    n, length = codes.shape[:2]
    vision = np.zeros((n, length, 12, 16), np.float32)
    return save_sequences(tmp / name, codec=codec, vision=vision, motor=codes.astype(np.float32), **extra)


def test_loader_fits_a_file_without_codec_and_logs_the_fit(tmp_path):
    angles, codes = authors_codes(7.0)
    path = _file(tmp_path, "release.npz", codes)
    dm = SequenceDataModule(train_path=str(path))
    assert dm.codec_kwargs["width"] == pytest.approx(7.0, rel=0.01)
    assert dm.codec_source == "fit" and dm.codec_fit is not None and dm.codec_fit.rows > 0
    assert "fitted width" in dm.codec_fit.describe()
    joints = dm.training_batch()["joints"].numpy()  # no 'joints' array: decoded with the fitted codec
    np.testing.assert_allclose(joints, angles, atol=0.1)


def test_loader_refuses_non_softmax_motor_naming_file_and_key(tmp_path):
    codes = np.random.default_rng(0).dirichlet(np.ones(10), size=(3, 8, 2))
    path = _file(tmp_path, "noise.npz", codes)
    with pytest.raises(DataFileError) as err:
        _ = SequenceDataModule(train_path=str(path)).codec_kwargs
    msg = str(err.value)
    assert str(path) in msg and "[key 'motor']" in msg and "data.init_args.codec_width" in msg


def test_configured_width_and_stored_codec_are_used_without_fitting(tmp_path):
    _, codes = authors_codes(7.0)
    plain = _file(tmp_path, "plain.npz", codes)
    dm = SequenceDataModule(train_path=str(plain), codec_width=9.0)
    assert dm.codec_kwargs["width"] == 9.0 and dm.codec_source == "config"
    # a file written by this project stores low, high, units, width and is read back as such
    stored = SoftmaxCodec(-10.0, 130.0, 10, 7.0)
    path = _file(tmp_path, "ours.npz", stored.encode(np.full((2, 5, 2), 60.0)), codec=stored)
    assert load_sequences(path).codec.kwargs == stored.kwargs
    dm = SequenceDataModule(train_path=str(path))
    assert dm.codec_kwargs == stored.kwargs and dm.codec_source == "file" and dm.codec_fit is None


def test_test_file_encoded_otherwise_is_refused(tmp_path):
    _, codes = authors_codes(7.0)
    train = _file(tmp_path, "train.npz", codes)
    _, wide = authors_codes(13.0, seed=1)
    other = _file(tmp_path, "test.npz", wide)
    dm = SequenceDataModule(train_path=str(train), test_path=str(other))
    with pytest.raises(DataFileError, match=r"test\.npz \[key 'motor'\].*encoded differently"):
        dm.setup("test")
    stored = _file(tmp_path, "stored.npz", codes, codec=SoftmaxCodec(width=13.0))
    dm = SequenceDataModule(train_path=str(train), test_path=str(stored))
    with pytest.raises(DataFileError, match=r"\[key 'codec'\]"):
        dm.setup("test")
    same = _file(tmp_path, "same.npz", codes[:2], codec=dm.codec)
    dm = SequenceDataModule(train_path=str(train), test_path=str(same))
    dm.setup("test")  # the training codec, stored: accepted


def test_bad_codec_array_names_file_and_key(tmp_path):
    _, codes = authors_codes(7.0)
    path = _file(tmp_path, "bad.npz", codes, codec=SoftmaxCodec(units=8))
    with pytest.raises(DataFileError, match=r"bad\.npz \[key 'codec'\].*8 units"):
        load_sequences(path)


def test_simulated_data_carries_its_codec():
    from datamodules import PrimitivesDataModule

    dm = PrimitivesDataModule(data_dir="unused", codec_low=0.0, codec_high=90.0, softmax_units=10)
    assert dm._codec_args == (0.0, 90.0, 10.0)  # the simulator's width, passed on: never fitted

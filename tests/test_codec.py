"""Joint-angle codec: encoding properties and the decode round trip."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from pvmdnn.codec import SoftmaxCodec

angles_in_range = arrays(
    np.float64, st.tuples(st.integers(1, 5), st.integers(1, 3)), elements=st.floats(0.0, 120.0, allow_nan=False)
)


@settings(max_examples=60, deadline=None)
@given(angles_in_range, st.integers(3, 16), st.floats(0.3, 2.0))
def test_round_trip_recovers_angles(angles, units, width_factor):
    codec = SoftmaxCodec(0, 120, units, width=120 / (units - 1) * width_factor)
    codes = codec.encode(angles)
    assert codes.shape == (*angles.shape, units)
    np.testing.assert_allclose(codes.sum(-1), 1.0, atol=1e-5)
    assert (codes >= 0).all()
    np.testing.assert_allclose(codec.decode(codes.astype(np.float64)), angles, atol=0.05)


def test_reference_values_and_peak_unit():
    codec = SoftmaxCodec()
    np.testing.assert_allclose(codec.references, np.linspace(0, 120, 10))
    codes = codec.encode(np.array([0.0, 120.0, 40.0]))
    assert list(codes.argmax(-1)) == [0, 9, 3]  # 40 deg is the 4th reference (0, 13.3, 26.7, 40)


def test_decode_is_exact_at_range_edges_unlike_the_expectation():
    codec = SoftmaxCodec()
    codes = codec.encode(np.array([0.0, 120.0]))
    expectation = (codes * codec.references).sum(-1)
    assert abs(expectation[0] - 0.0) > 1.0  # the naive decoder is biased at the edges
    np.testing.assert_allclose(codec.decode(codes), [0.0, 120.0], atol=1e-3)


def test_torch_and_numpy_agree_and_preserve_type():
    codec = SoftmaxCodec(-30, 90, 8)
    a = np.array([[-30.0, 10.0], [55.5, 90.0]])
    t = codec.encode(torch.tensor(a, dtype=torch.float32))
    assert isinstance(t, torch.Tensor) and t.shape == (2, 2, 8)
    np.testing.assert_allclose(t.numpy(), codec.encode(a), atol=1e-6)
    back = codec.decode(t)
    assert isinstance(back, torch.Tensor)
    np.testing.assert_allclose(back.numpy(), a, atol=0.05)


def test_decode_of_a_blurred_prediction_lies_between_the_peaks():
    codec = SoftmaxCodec()
    mix = 0.5 * codec.encode(np.array([40.0])) + 0.5 * codec.encode(np.array([53.33]))
    assert 40.0 < codec.decode(mix)[0] < 53.34


@pytest.mark.parametrize(
    ("kwargs", "match"), [({"units": 1}, "units"), ({"low": 5, "high": 5}, "high"), ({"width": 0.0}, "width")]
)
def test_bad_codec_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SoftmaxCodec(**kwargs)


def test_decode_rejects_wrong_unit_count():
    with pytest.raises(ValueError, match="codec expects 10"):
        SoftmaxCodec().decode(np.full((3, 8), 1 / 8))

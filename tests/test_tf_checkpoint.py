"""Tests of the numpy reader of TensorFlow V2 checkpoints (pvmdnn.tf_checkpoint) on bundles written here.

:func:`write_bundle` writes the format from its specification (LevelDB table, BundleHeaderProto and
BundleEntryProto), independently of the reader, so the reader is tested on files it did not make.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from pvmdnn.tf_checkpoint import TABLE_MAGIC, CheckpointError, crc32c, mask_crc, read_bundle, read_index


# ---------------------------------------------------------------- a writer, from the format's description
def varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        out.append(b | (0x80 if n else 0))
        if not n:
            return bytes(out)


def field_varint(number: int, value: int) -> bytes:
    return varint(number << 3) + varint(value)


def field_bytes(number: int, value: bytes) -> bytes:
    return varint(number << 3 | 2) + varint(len(value)) + value


def entry_proto(array: np.ndarray, offset: int, crc: int) -> bytes:
    dims = b"".join(field_bytes(2, field_varint(1, d)) for d in array.shape)
    return (
        field_varint(1, 1)  # DT_FLOAT
        + field_bytes(2, dims)
        + field_varint(4, offset)
        + field_varint(5, array.nbytes)
        + varint(6 << 3 | 5)
        + struct.pack("<I", crc)
    )


def block(entries: list[tuple[bytes, bytes]]) -> bytes:
    body = b"".join(varint(0) + varint(len(k)) + varint(len(v)) + k + v for k, v in entries)
    body += struct.pack("<I", 0) + struct.pack("<I", 1)  # one restart point at 0
    return body + bytes([0]) + struct.pack("<I", mask_crc(crc32c(body + bytes([0]))))


def write_bundle(prefix: Path, tensors: dict[str, np.ndarray]) -> None:
    """A one-shard TF V2 bundle of float32 ``tensors`` at ``prefix``."""
    data, entries = b"", [(b"", field_varint(1, 1))]  # header: one shard, little endian
    for name in sorted(tensors):
        raw = np.ascontiguousarray(tensors[name], dtype="<f4").tobytes()
        entries.append((name.encode(), entry_proto(np.asarray(tensors[name]), len(data), mask_crc(crc32c(raw)))))
        data += raw
    data_block = block(entries)
    meta = block([])
    index = block([(b"\xff", varint(0) + varint(len(data_block) - 5))])
    table = data_block + meta + index
    meta_handle = varint(len(data_block)) + varint(len(meta) - 5)
    index_handle = varint(len(data_block) + len(meta)) + varint(len(index) - 5)
    footer = (meta_handle + index_handle).ljust(40, b"\0") + struct.pack("<Q", TABLE_MAGIC)
    Path(f"{prefix}.index").write_bytes(table + footer)
    Path(f"{prefix}.data-00000-of-00001").write_bytes(data)


@pytest.fixture
def bundle(tmp_path):
    rng = np.random.default_rng(0)
    tensors = {
        "a/Matrix": rng.normal(size=(3, 4)).astype(np.float32),
        "b/Bias": rng.normal(size=(5,)).astype(np.float32),
        "c": rng.normal(size=(2, 1, 1, 3)).astype(np.float32),
    }
    prefix = tmp_path / "net.ckpt"
    write_bundle(prefix, tensors)
    return prefix, tensors


def test_crc32c_of_known_strings():
    # RFC 3720, B.4: 32 bytes of zeros, 32 of 0xff; and the standard check value of "123456789"
    assert crc32c(bytes(32)) == 0x8A9136AA
    assert crc32c(b"\xff" * 32) == 0x62A8AB43
    assert crc32c(b"123456789") == 0xE3069283


def test_reads_names_shapes_and_values(bundle):
    prefix, tensors = bundle
    shards, entries = read_index(prefix)
    assert shards == 1 and set(entries) == set(tensors)
    assert entries["c"].shape == (2, 1, 1, 3)
    out = read_bundle(prefix)
    for name, x in tensors.items():
        np.testing.assert_array_equal(out[name], x)
    assert set(read_bundle(prefix, {"b/Bias"})) == {"b/Bias"}


def test_a_missing_tensor_is_named(bundle):
    prefix, _ = bundle
    with pytest.raises(CheckpointError, match="no tensor 'w_out'"):
        read_bundle(prefix, {"a/Matrix", "w_out"})


def test_a_corrupt_data_file_fails_its_crc(bundle):
    prefix, tensors = bundle
    data = Path(f"{prefix}.data-00000-of-00001")
    raw = bytearray(data.read_bytes())
    raw[tensors["a/Matrix"].nbytes + 2] ^= 0x10  # a bit of b/Bias (sorted after a/Matrix)
    data.write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match=r"corrupt \(tensor 'b/Bias' does not match its stored CRC32C\)"):
        read_bundle(prefix)
    assert set(read_bundle(prefix, {"a/Matrix"})) == {"a/Matrix"}  # the intact tensor still reads


def test_a_truncated_data_file_is_named(bundle):
    prefix, _ = bundle
    data = Path(f"{prefix}.data-00000-of-00001")
    data.write_bytes(data.read_bytes()[:-8])
    with pytest.raises(CheckpointError, match=r"data-00000-of-00001: truncated \(tensor 'c' ends at byte"):
        read_bundle(prefix)


def test_a_broken_index_or_a_missing_file_is_named(bundle, tmp_path):
    prefix, _ = bundle
    index = Path(f"{prefix}.index")
    raw = bytearray(index.read_bytes())
    raw[10] ^= 0xFF  # inside the data block: its CRC no longer matches
    index.write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match=r"\.index: corrupt \(a table block's CRC32C does not match\)"):
        read_index(prefix)
    index.write_bytes(bytes(raw[:-3]))
    with pytest.raises(CheckpointError, match="not a TensorFlow checkpoint index"):
        read_index(prefix)
    with pytest.raises(CheckpointError, match="no such file"):
        read_index(tmp_path / "nothing")
    write_bundle(tmp_path / "other", {"x": np.zeros(2, np.float32)})
    Path(tmp_path / "other.data-00000-of-00001").unlink()
    with pytest.raises(CheckpointError, match=r"other\.data-00000-of-00001: no such file"):
        read_bundle(tmp_path / "other")

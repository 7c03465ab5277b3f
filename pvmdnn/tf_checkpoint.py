"""Read a TensorFlow V2 checkpoint (a tensor bundle) with numpy only: no TensorFlow at run time.

A bundle ``PREFIX`` is two kinds of file:

* ``PREFIX.index``: a LevelDB-style sorted table. Its empty key holds a ``BundleHeaderProto`` (number
  of data shards, endianness); every other key is a tensor's name and holds a ``BundleEntryProto``
  (dtype, shape, shard, offset, size and the masked CRC32C of the tensor's bytes).
* ``PREFIX.data-SSSSS-of-NNNNN``: the raw little-endian tensor bytes of each shard.

:func:`read_bundle` checks the table's magic number and block checksums, every entry's dtype, shape and
size, and every tensor's CRC32C; any mismatch raises :class:`CheckpointError` naming the file and the
tensor. Only the few protobuf fields the format needs are decoded, by hand.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

TABLE_MAGIC = 0xDB4775248B80FB57
FOOTER_SIZE = 48  # two block handles padded to 40 bytes, then the 8-byte magic
BLOCK_TRAILER = 5  # compression type (1 byte) + masked CRC32C (4 bytes)

# tensorflow/core/framework/types.proto -> numpy
DTYPES = {1: np.float32, 2: np.float64, 3: np.int32, 9: np.int64, 10: np.bool_}


class CheckpointError(ValueError):
    """A checkpoint file is missing, truncated or corrupt, or holds an unexpected tensor."""


def _crc_table() -> list[int]:
    table = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1
        table.append(c)
    return table


_CRC_TABLE = _crc_table()


def crc32c(data: bytes) -> int:
    """CRC-32C (Castagnoli) of ``data``, as TensorFlow and LevelDB compute it."""
    crc = 0xFFFFFFFF
    table = _CRC_TABLE
    for b in data:
        crc = table[(crc ^ b) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


def mask_crc(crc: int) -> int:
    """LevelDB's masked CRC (stored so that a CRC of data holding CRCs is not degenerate)."""
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def _varint(buf: bytes, pos: int) -> tuple[int, int]:
    result, shift = 0, 0
    while True:
        if pos >= len(buf):
            raise IndexError("varint runs past the end")
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, pos
        shift += 7


def _proto_fields(buf: bytes) -> list[tuple[int, int | bytes]]:
    """(field number, value) pairs of a serialized protobuf message (varints as int, the rest as bytes)."""
    out, pos = [], 0
    while pos < len(buf):
        tag, pos = _varint(buf, pos)
        number, wire = tag >> 3, tag & 7
        if wire == 0:
            value, pos = _varint(buf, pos)
        elif wire == 1:
            value, pos = buf[pos : pos + 8], pos + 8
        elif wire == 2:
            n, pos = _varint(buf, pos)
            value, pos = buf[pos : pos + n], pos + n
        elif wire == 5:
            value, pos = buf[pos : pos + 4], pos + 4
        else:
            raise ValueError(f"unsupported protobuf wire type {wire}")
        if pos > len(buf):
            raise ValueError("protobuf field runs past the end")
        out.append((number, value))
    return out


@dataclass(frozen=True)
class TensorEntry:
    """Where a tensor lies in the bundle (``BundleEntryProto``)."""

    name: str
    dtype: int
    shape: tuple[int, ...]
    shard: int
    offset: int
    size: int
    crc32c: int  # masked, as stored

    @classmethod
    def parse(cls, name: str, buf: bytes) -> TensorEntry:
        dtype = shard = offset = size = crc = 0
        shape: list[int] = []
        for number, value in _proto_fields(buf):
            if number == 1:
                dtype = int(value)
            elif number == 2:  # TensorShapeProto: repeated Dim (size = 1) in field 2
                for dnum, dim in _proto_fields(value):
                    if dnum == 2:
                        shape.append(next((int(v) for n, v in _proto_fields(dim) if n == 1), 0))
            elif number == 3:
                shard = int(value)
            elif number == 4:
                offset = int(value)
            elif number == 5:
                size = int(value)
            elif number == 6:
                crc = struct.unpack("<I", value)[0]
            elif number == 7:
                raise ValueError("partitioned (sliced) variables are not supported")
        return cls(name, dtype, tuple(shape), shard, offset, size, crc)


def _read_block(data: bytes, offset: int, size: int, path: Path) -> list[tuple[bytes, bytes]]:
    """The (key, value) entries of one table block, after checking its trailer's CRC."""
    end = offset + size
    if end + BLOCK_TRAILER > len(data):
        raise CheckpointError(f"{path}: truncated (a table block ends at byte {end + BLOCK_TRAILER} of {len(data)})")
    block = data[offset:end]
    kind, stored = data[end], struct.unpack("<I", data[end + 1 : end + 5])[0]
    if mask_crc(crc32c(block + bytes([kind]))) != stored:
        raise CheckpointError(f"{path}: corrupt (a table block's CRC32C does not match)")
    if kind != 0:
        raise CheckpointError(f"{path}: compressed table blocks (type {kind}) are not supported")
    if size < 4:
        raise CheckpointError(f"{path}: corrupt (a table block of {size} bytes)")
    restarts = struct.unpack("<I", block[-4:])[0]
    limit = size - 4 - 4 * restarts
    entries, pos, key = [], 0, b""
    while pos < limit:
        shared, pos = _varint(block, pos)
        unshared, pos = _varint(block, pos)
        vlen, pos = _varint(block, pos)
        key = key[:shared] + block[pos : pos + unshared]
        pos += unshared
        entries.append((key, block[pos : pos + vlen]))
        pos += vlen
    return entries


def read_index(prefix: str | Path) -> tuple[int, dict[str, TensorEntry]]:
    """(number of data shards, tensor name -> :class:`TensorEntry`) of the bundle ``prefix``."""
    path = Path(f"{prefix}.index")
    if not path.is_file():
        raise CheckpointError(f"{path}: no such file (the checkpoint prefix is the path without .index)")
    data = path.read_bytes()
    if len(data) < FOOTER_SIZE or struct.unpack("<Q", data[-8:])[0] != TABLE_MAGIC:
        raise CheckpointError(f"{path}: not a TensorFlow checkpoint index (no table magic number at its end)")
    try:
        footer = data[-FOOTER_SIZE:-8]
        _, pos = _varint(footer, 0)  # metaindex offset
        _, pos = _varint(footer, pos)  # metaindex size
        index_offset, pos = _varint(footer, pos)
        index_size, _ = _varint(footer, pos)
        handles = []
        for _, value in _read_block(data, index_offset, index_size, path):
            off, p = _varint(value, 0)
            handles.append((off, _varint(value, p)[0]))
        raw = [kv for off, size in handles for kv in _read_block(data, off, size, path)]
    except (IndexError, ValueError) as err:
        if isinstance(err, CheckpointError):
            raise
        raise CheckpointError(f"{path}: corrupt table ({err})") from None
    shards, entries = 1, {}
    for key, value in raw:
        name = key.decode("utf-8", "replace")
        try:
            if key == b"":  # BundleHeaderProto: num_shards (1), endianness (2: 0 little)
                fields = dict(_proto_fields(value))
                shards = int(fields.get(1, 1))
                if int(fields.get(2, 0)) != 0:
                    raise CheckpointError(f"{path}: a big-endian bundle is not supported")
                continue
            entries[name] = TensorEntry.parse(name, value)
        except (IndexError, ValueError) as err:
            if isinstance(err, CheckpointError):
                raise
            raise CheckpointError(f"{path}: corrupt entry for tensor {name!r} ({err})") from None
    return shards, entries


def read_bundle(prefix: str | Path, names: set[str] | None = None) -> dict[str, np.ndarray]:
    """Tensors of the bundle ``prefix`` (all, or those in ``names``), each checked against its CRC32C.

    Raises:
        CheckpointError: naming the file and, where it is one tensor's, the tensor.
    """
    shards, entries = read_index(prefix)
    if names is not None:
        missing = sorted(set(names) - set(entries))
        if missing:
            raise CheckpointError(f"{prefix}.index: no tensor {missing[0]!r}")
    out: dict[str, np.ndarray] = {}
    cache: dict[int, bytes] = {}
    for name, e in sorted(entries.items()):
        if names is not None and name not in names:
            continue
        if e.shard >= shards:
            raise CheckpointError(f"{prefix}.index: tensor {name!r} in shard {e.shard} of {shards}")
        shard_path = Path(f"{prefix}.data-{e.shard:05d}-of-{shards:05d}")
        if e.shard not in cache:
            if not shard_path.is_file():
                raise CheckpointError(f"{shard_path}: no such file (a data shard of the checkpoint)")
            cache[e.shard] = shard_path.read_bytes()
        blob = cache[e.shard]
        if e.dtype not in DTYPES:
            raise CheckpointError(f"{prefix}.index: tensor {name!r} has TensorFlow dtype {e.dtype}, not supported")
        dtype = np.dtype(DTYPES[e.dtype])
        want = int(np.prod(e.shape, dtype=np.int64)) * dtype.itemsize
        if want != e.size:
            raise CheckpointError(f"{prefix}.index: tensor {name!r} of shape {e.shape} is listed with {e.size} bytes")
        if e.offset + e.size > len(blob):
            raise CheckpointError(
                f"{shard_path}: truncated (tensor {name!r} ends at byte {e.offset + e.size} of {len(blob)})"
            )
        raw = blob[e.offset : e.offset + e.size]
        if mask_crc(crc32c(raw)) != e.crc32c:
            raise CheckpointError(f"{shard_path}: corrupt (tensor {name!r} does not match its stored CRC32C)")
        out[name] = np.frombuffer(raw, dtype=dtype.newbyteorder("<")).reshape(e.shape).copy()
    return out

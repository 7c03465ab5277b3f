"""Visuo-proprioceptive sequences on disk: the `.npz` layout, validation, atomic writes.

The layout is the one of the authors' TensorFlow release, plus optional extras:

=============  ===================  =====================================================
key            shape / dtype        meaning
=============  ===================  =====================================================
``vision``     (N, L, H, W) float   grayscale frames V^t in [-1, 1]
``motor``      (N, L, D, S) float   proprioception P^t, one softmax group per joint
``idxd``       (N,) int             optional sequence indices (selects learned u^0)
``joints``     (N, L, D) float      optional joint angles in degrees
``names``      (N,) str             optional primitive / sequence names
``gesture``    (N,) str             optional gesture type (e.g. left, right, both)
``labels``     (N, L) int           optional per-step primitive label (ERS test data)
``codec``      (4,) float           optional softmax codec of ``motor``: low, high, units, width σ
=============  ===================  =====================================================

Files written by this project carry ``codec``, so they are decoded without fitting; for a file
without it (the authors' release) the loader fits σ from the codes (:func:`pvmdnn.codec.fit_codec`).
"""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pvmdnn.atomic import atomic_open
from pvmdnn.codec import SoftmaxCodec

REQUIRED_KEYS = ("vision", "motor")
RANKS = {"vision": 4, "motor": 4, "idxd": 1, "joints": 3, "names": 1, "gesture": 1, "labels": 2, "codec": 1}


class DataFileError(ValueError):
    """A data file is missing, unreadable or does not match the expected layout."""


@dataclass
class SequenceData:
    """Validated arrays of one `.npz` file (see the module docstring for the layout)."""

    path: Path
    vision: np.ndarray
    motor: np.ndarray
    idxd: np.ndarray
    joints: np.ndarray | None = None
    names: list[str] | None = None
    gesture: list[str] | None = None
    labels: np.ndarray | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    codec: SoftmaxCodec | None = None

    @property
    def num_sequences(self) -> int:
        return int(self.vision.shape[0])

    @property
    def length(self) -> int:
        return int(self.vision.shape[1])

    @property
    def image_size(self) -> tuple[int, int]:
        return int(self.vision.shape[2]), int(self.vision.shape[3])

    @property
    def num_joints(self) -> int:
        return int(self.motor.shape[2])

    @property
    def softmax_units(self) -> int:
        return int(self.motor.shape[3])


def _fail(path: Path, key: str | None, msg: str) -> DataFileError:
    where = f"{path}" if key is None else f"{path} [key '{key}']"
    return DataFileError(f"{where}: {msg}")


def load_sequences(
    path: str | os.PathLike,
    image_size: tuple[int, int] | None = None,
    num_joints: int | None = None,
    softmax_units: int | None = None,
    softmax_tol: float = 1e-3,
) -> SequenceData:
    """Load and validate a `.npz` sequence file.

    Args:
        path: The file.
        image_size: If given, the (H, W) the frames must have.
        num_joints: If given, the D the motor array must have.
        softmax_units: If given, the S the motor array must have.
        softmax_tol: Allowed deviation of a softmax row's sum from 1.

    Raises:
        DataFileError: naming the file and key, for a missing file, a file that is
            not an npz or is truncated, a missing key, a wrong rank or shape, values
            out of range, softmax rows that do not sum to 1, or NaN / inf values.
    """
    path = Path(path)
    if not path.is_file():
        raise _fail(path, None, "file not found (expected an .npz with keys 'vision' and 'motor')")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as e:
        raise _fail(path, None, f"not a readable .npz file (truncated or corrupt?): {e}") from e
    for key in REQUIRED_KEYS:
        if key not in arrays:
            raise _fail(path, key, f"missing required key; file has {sorted(arrays)}")
    for key, rank in RANKS.items():
        if key in arrays and arrays[key].ndim != rank:
            raise _fail(path, key, f"expected rank {rank}, got shape {arrays[key].shape}")

    vision = arrays.pop("vision")
    motor = arrays.pop("motor")
    for key, a in (("vision", vision), ("motor", motor)):
        if not np.issubdtype(a.dtype, np.floating):
            raise _fail(path, key, f"expected a float array, got dtype {a.dtype}")
        if not np.isfinite(a).all():
            raise _fail(path, key, f"contains {int((~np.isfinite(a)).sum())} NaN/inf values")
    vision = vision.astype(np.float32, copy=False)
    motor = motor.astype(np.float32, copy=False)
    n, length = vision.shape[:2]
    if n < 1 or length < 2:
        raise _fail(path, "vision", f"need at least 1 sequence of length >= 2, got shape {vision.shape}")
    if motor.shape[:2] != (n, length):
        raise _fail(path, "motor", f"expected leading shape (N, L) = {(n, length)}, got {motor.shape[:2]}")
    lo, hi = float(vision.min()), float(vision.max())
    if lo < -1.0 - 1e-5 or hi > 1.0 + 1e-5:
        raise _fail(path, "vision", f"values must lie in [-1, 1], got range [{lo:.4g}, {hi:.4g}]")
    if motor.min() < 0:
        raise _fail(path, "motor", f"softmax codes must be >= 0, got minimum {motor.min():.4g}")
    sums = motor.sum(-1)
    worst = float(np.abs(sums - 1).max())
    if worst > softmax_tol:
        raise _fail(
            path,
            "motor",
            f"softmax rows must sum to 1 along the last axis, worst row sums to "
            f"{sums.flat[np.abs(sums - 1).argmax()]:.4g}",
        )
    if image_size is not None and tuple(vision.shape[2:]) != tuple(image_size):
        raise _fail(
            path, "vision", f"frames are {tuple(vision.shape[2:])} (H, W), the model expects {tuple(image_size)}"
        )
    if num_joints is not None and motor.shape[2] != num_joints:
        raise _fail(path, "motor", f"has {motor.shape[2]} joints, expected {num_joints}")
    if softmax_units is not None and motor.shape[3] != softmax_units:
        raise _fail(path, "motor", f"has {motor.shape[3]} softmax units per joint, expected {softmax_units}")

    idxd = arrays.pop("idxd", None)
    if idxd is None:
        idxd = np.arange(n)
    elif idxd.shape != (n,) or not np.issubdtype(idxd.dtype, np.integer) or idxd.min() < 0:
        raise _fail(path, "idxd", f"expected ({n},) non-negative integers, got {idxd.shape} {idxd.dtype}")
    joints = arrays.pop("joints", None)
    if joints is not None:
        if joints.shape != motor.shape[:3]:
            raise _fail(path, "joints", f"expected shape {motor.shape[:3]}, got {joints.shape}")
        if not np.isfinite(joints).all():
            raise _fail(path, "joints", "contains NaN/inf values")
        joints = joints.astype(np.float32, copy=False)
    labels = arrays.pop("labels", None)
    if labels is not None and labels.shape != (n, length):
        raise _fail(path, "labels", f"expected shape {(n, length)}, got {labels.shape}")
    codec = None
    if "codec" in arrays:
        a = arrays.pop("codec")
        if a.shape != (4,) or not np.issubdtype(a.dtype, np.number) or not np.isfinite(a).all():
            raise _fail(path, "codec", f"expected 4 finite numbers (low, high, units, width), got {a.shape} {a.dtype}")
        try:
            codec = SoftmaxCodec.from_array(a)
        except ValueError as e:
            raise _fail(path, "codec", str(e)) from e
        if codec.units != motor.shape[3]:
            raise _fail(path, "codec", f"says {codec.units} units per joint but 'motor' has {motor.shape[3]}")
    names = gesture = None
    for key in ("names", "gesture"):
        a = arrays.pop(key, None)
        if a is not None:
            if a.shape != (n,):
                raise _fail(path, key, f"expected shape ({n},), got {a.shape}")
            if key == "names":
                names = [str(s) for s in a]
            else:
                gesture = [str(s) for s in a]
    return SequenceData(path, vision, motor, idxd.astype(np.int64), joints, names, gesture, labels, arrays, codec)


def save_sequences(
    path: str | os.PathLike,
    sidecar: dict[str, Any] | None = None,
    codec: SoftmaxCodec | np.ndarray | None = None,
    **arrays: np.ndarray,
) -> Path:
    """Write arrays as `.npz` atomically (temporary file in the same folder, then rename).

    ``codec`` (the codec that made ``motor``) is stored as the ``codec`` array, so the file is read
    back without fitting. A JSON sidecar (``<name>.json``) is written the same way when given. A
    killed writer leaves either the old file or none, never a half file.
    """
    path = Path(path)
    if codec is not None:  # a SoftmaxCodec, or its (4,) array
        arrays["codec"] = codec.as_array() if isinstance(codec, SoftmaxCodec) else np.asarray(codec, np.float64)
    with atomic_open(path, "wb") as f:
        np.savez(f, **arrays)
    if sidecar is not None:
        write_json_atomic(path.with_suffix(".json"), sidecar)
    return path


def write_json_atomic(path: str | os.PathLike, obj: Any) -> Path:
    """Write JSON atomically (temporary file, then rename)."""
    path = Path(path)
    with atomic_open(path, "w") as f:
        json.dump(obj, f, indent=2, sort_keys=True, default=str)
    return path

"""LightningDataModule over recorded visuo-proprioceptive `.npz` sequences."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from lightning.pytorch.utilities import rank_zero_info, rank_zero_warn
from torch.utils.data import DataLoader, Dataset

from datamodules.sequences import DataFileError, SequenceData, load_sequences
from pvmdnn.codec import CodecFit, CodecFitError, SoftmaxCodec, fit_codec

CODEC_WIDTH_KEY = "data.init_args.codec_width"
#: Largest relative difference between the training codec's width and a val / test file's own.
CODEC_WIDTH_TOLERANCE = 0.02


def draws_of(data: SequenceData) -> np.ndarray:
    """(N,) int64 draw of every sequence of a file: its ``draw`` array, or 0 for all when it has none."""
    draw = data.extra.get("draw")
    if draw is None:
        return np.zeros(data.num_sequences, dtype=np.int64)
    if draw.shape != (data.num_sequences,) or not np.issubdtype(draw.dtype, np.integer):
        raise DataFileError(
            f"{data.path} [key 'draw']: expected ({data.num_sequences},) integers, got {draw.shape} {draw.dtype}"
        )
    return draw.astype(np.int64)


class SequenceDataset(Dataset):
    """One item per sequence: ``vision`` (L, H, W), ``motor`` (L, D, S), ``joints`` (L, D),
    ``idxd`` (), ``labels`` (L,) (-1 where unknown), ``index`` () (the item's position in the dataset, by which
    ``trainer.test`` under DDP tells the distributed sampler's padding repeats apart)."""

    def __init__(self, data: SequenceData, codec: SoftmaxCodec) -> None:
        self.data = data
        self.vision = torch.from_numpy(np.ascontiguousarray(data.vision))
        self.motor = torch.from_numpy(np.ascontiguousarray(data.motor))
        joints = data.joints if data.joints is not None else codec.decode(data.motor)
        self.joints = torch.as_tensor(np.asarray(joints), dtype=torch.float32)
        self.idxd = torch.from_numpy(data.idxd)
        labels = data.labels if data.labels is not None else np.full(data.vision.shape[:2], -1)
        self.labels = torch.as_tensor(labels, dtype=torch.long)

    def __len__(self) -> int:
        return self.data.num_sequences

    def as_batch(self) -> dict[str, torch.Tensor]:
        """Every sequence at once, as a collated batch would hold them: (N, L, ...) tensors."""
        return {
            "vision": self.vision,
            "motor": self.motor,
            "joints": self.joints,
            "idxd": self.idxd,
            "labels": self.labels,
            "index": torch.arange(len(self)),
        }

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {k: v[i] for k, v in self.as_batch().items()}


class SequenceDataModule(L.LightningDataModule):
    """Loads train / val / ERS validation / test `.npz` files in the layout of :mod:`datamodules.sequences`.

    Three splits: the training sequences (and the validation loss, on ``val_path``); the
    ERS *validation* sequences (``val_ers_path``), on which ERS settings are chosen and
    which ``callbacks.ERSEvaluation`` scores; the *test* sequences (``test_path``), used
    for nothing but ``trainer.test``. A file may hold several draws of ERS sequences, told
    apart by an optional ``draw`` (N,) integer array (absent: one draw, 0).

    All training sequences form one batch by default, as in the paper (16 at once).
    Sizes the model needs (``image_size``, ``num_joints``, ``softmax_units``,
    ``num_sequences``, ``codec_kwargs``) are read from the training file and linked
    into the model by ``scripts/fit.py``.

    The softmax codec (which decodes ``motor`` to angles where a file has no ``joints``, and the
    network's predictions always) is, in this order: the configured ``codec_width`` over
    [``codec_low``, ``codec_high``]; the training file's ``codec`` array (files written by this
    project); else σ fitted from the training codes (:func:`~pvmdnn.codec.fit_codec`), logged with
    the fit's residual (``codec_source`` says which, ``codec_fit`` holds the fit). Codes that are
    not a Gaussian softmax over evenly spaced references are refused, naming the file and key.
    Val and test files must agree with that codec (their ``codec`` array or their own fitted width).

    ``setup("fit")`` loads and checks every file the run will read (the ERS validation file too), and the test file
    when one is configured (unless ``validate_test_on_fit`` is ``False``; ``scripts/fit.py`` sets it to the
    run's ``test_after_fit``), so a missing or mis-sized file fails before the first training step.

    Args:
        train_path: Training sequences (one learned initial state each).
        val_path: Validation sequences; defaults to the training file (generation checks).
        test_path: ERS test sequences (optional; ``trainer.test`` needs it).
        val_ers_path: ERS validation sequences (optional; ``callbacks.ERSEvaluation`` needs it). Must not
            be the test file: settings chosen on it would then be scored on the sequences they were chosen on.
        batch_size: Sequences per batch; ``None`` puts all of them in one batch.
        codec_low: Lowest softmax reference angle (degrees).
        codec_high: Highest softmax reference angle (degrees).
        codec_width: Softmax Gaussian width σ (degrees); ``None``: the training file's ``codec``
            array, else fitted from its codes.
        num_workers: DataLoader workers.
    """

    def __init__(
        self,
        train_path: str | None = None,
        val_path: str | None = None,
        test_path: str | None = None,
        val_ers_path: str | None = None,
        batch_size: int | None = None,
        codec_low: float = 0.0,
        codec_high: float = 120.0,
        codec_width: float | None = None,
        num_workers: int = 0,
    ) -> None:
        super().__init__()
        if batch_size is not None and batch_size < 1:
            raise ValueError(f"data.batch_size must be >= 1 or null (all sequences), got {batch_size}")
        self.train_path = train_path
        self.val_path = val_path
        self.test_path = test_path
        self.val_ers_path = val_ers_path
        self.batch_size = batch_size
        self.codec = SoftmaxCodec(codec_low, codec_high, 10, codec_width)  # units fixed on load
        self._codec_args = (codec_low, codec_high, codec_width)
        self.codec_source: str | None = None  # "config", "file" or "fit", once the training file is read
        self.codec_fit: CodecFit | None = None
        self.num_workers = num_workers
        self._train: SequenceData | None = None
        self._val: SequenceData | None = None
        self._test: SequenceData | None = None
        self._val_ers: SequenceData | None = None
        self.validate_test_on_fit = True

    # ----------------------------------------------------------------- sizes
    def _paths(self) -> None:
        """Hook for subclasses that decide the file paths (e.g. simulate then cache)."""

    @property
    def train_data(self) -> SequenceData:
        if self._train is None:
            self._paths()
            if self.train_path is None:
                raise ValueError("data.train_path is not set: give the training .npz file")
            self._train = load_sequences(self.train_path)
            self.codec, self.codec_source, self.codec_fit = self._resolve_codec(self._train)
        return self._train

    def _resolve_codec(self, data: SequenceData) -> tuple[SoftmaxCodec, str, CodecFit | None]:
        """(codec, source, fit) of the training file: the configured width, the file's, or a fit."""
        low, high, width = self._codec_args
        if width is not None:
            return SoftmaxCodec(low, high, data.softmax_units, width), "config", None
        if data.codec is not None:
            rank_zero_info(f"{data.path}: softmax codec from the file's 'codec' array: {data.codec}")
            return data.codec, "file", None
        try:
            fit = fit_codec(data.motor, low, high)
        except CodecFitError as e:
            raise DataFileError(
                f"{data.path} [key 'motor']: cannot read a softmax codec from the codes: {e}. Expected Gaussian "
                f"softmax groups over {data.softmax_units} evenly spaced references {low:g}..{high:g} "
                f"(data.init_args.codec_low / codec_high); give the width as {CODEC_WIDTH_KEY} if it is known"
            ) from e
        rank_zero_info(f"{data.path}: no 'codec' array and no {CODEC_WIDTH_KEY}: {fit.describe()}; decoding with it")
        if fit.peak_outside > 0.05:
            rank_zero_warn(
                f"{data.path} [key 'motor']: {fit.peak_outside:.0%} of the softmax groups peak more than one "
                f"reference spacing outside {low:g}..{high:g}: check data.init_args.codec_low / codec_high"
            )
        return fit.codec, "fit", fit

    @property
    def image_size(self) -> tuple[int, int]:
        return self.train_data.image_size

    @property
    def num_joints(self) -> int:
        return self.train_data.num_joints

    @property
    def softmax_units(self) -> int:
        return self.train_data.softmax_units

    @property
    def num_sequences(self) -> int:
        return int(self.train_data.idxd.max()) + 1

    @property
    def codec_kwargs(self) -> dict[str, Any]:
        _ = self.train_data
        return self.codec.kwargs

    def model_sizes(self) -> dict[str, Any]:
        """The model arguments the data decides, by their ``PVMDNNModule`` names.

        ``image_size``, ``num_joints``, ``softmax_units``, ``num_sequences`` and ``codec``: what
        ``scripts/fit.py`` links from the data into the model, for building one from Python
        (``PVMDNNModule(**dm.model_sizes(), ...)`` or ``PVMDNNModule.from_datamodule(dm, ...)``).
        """
        return {
            "image_size": self.image_size,
            "num_joints": self.num_joints,
            "softmax_units": self.softmax_units,
            "num_sequences": self.num_sequences,
            "codec": self.codec_kwargs,
        }

    @property
    def sequence_info(self) -> dict[str, list[str]]:
        """Names and gesture types of the training sequences (for plots and recognition)."""
        d = self.train_data
        names = d.names or [f"seq{i}" for i in range(d.num_sequences)]
        return {"names": names, "gesture": d.gesture or ["?"] * d.num_sequences}

    def training_batch(self) -> dict[str, torch.Tensor]:
        """Every training sequence in one batch, whatever the sampler or process (for references)."""
        return SequenceDataset(self.train_data, self.codec).as_batch()

    # ----------------------------------------------------------------- loaders
    def _load_like_train(self, path: str | Path) -> SequenceData:
        t = self.train_data
        data = load_sequences(path, image_size=t.image_size, num_joints=t.num_joints, softmax_units=t.softmax_units)
        self._check_codec(data)
        return data

    def _check_codec(self, data: SequenceData) -> None:
        """Refuse a val / test file whose codes were made with another codec than the training codec."""
        c = self.codec
        if data.codec is not None:
            same = np.allclose(data.codec.as_array(), c.as_array(), rtol=1e-6, atol=1e-9)
            if not same:
                raise DataFileError(
                    f"{data.path} [key 'codec']: the file's codec {data.codec} differs from the training codec {c}"
                )
            return
        try:
            own = fit_codec(data.motor, c.low, c.high).codec.width
        except CodecFitError as e:
            raise DataFileError(f"{data.path} [key 'motor']: cannot read a softmax codec from the codes: {e}") from e
        if abs(own - c.width) > CODEC_WIDTH_TOLERANCE * c.width:
            raise DataFileError(
                f"{data.path} [key 'motor']: the codes have width σ = {own:.4g}, the training codec {c} "
                f"(σ = {c.width:.4g}): the two files were encoded differently"
            )

    @property
    def val_ers_data(self) -> SequenceData:
        """The ERS validation split (loaded on first use)."""
        if self._val_ers is None:
            self._paths()
            if self.val_ers_path is None:
                raise ValueError(
                    "data.val_ers_path is not set: callbacks.ERSEvaluation needs ERS validation sequences "
                    "(an .npz like the test file, but other sequences)"
                )
            if self.test_path is not None and Path(self.val_ers_path).resolve() == Path(self.test_path).resolve():
                raise ValueError(
                    f"data.val_ers_path and data.test_path are the same file ({self.val_ers_path}): the ERS "
                    "validation sequences must not be the test sequences"
                )
            self._val_ers = self._load_like_train(self.val_ers_path)
        return self._val_ers

    @property
    def test_data(self) -> SequenceData:
        """The test split (loaded on first use)."""
        if self._test is None:
            self.setup("test")
        return self._test

    def split_data(self, split: str) -> SequenceData:
        """``"val"``: the ERS validation split; ``"test"``: the test split."""
        if split not in ("val", "test"):
            raise ValueError(f"split must be 'val' (ERS validation) or 'test', got {split!r}")
        return self.val_ers_data if split == "val" else self.test_data

    def split_batch(self, split: str, draw: int | None = None) -> dict[str, torch.Tensor]:
        """Every sequence of a split (``"val"`` or ``"test"``), or of one of its draws, as one batch.

        Raises:
            ValueError: If the split holds no sequence of ``draw`` (naming the draws it holds).
        """
        data = self.split_data(split)
        batch = SequenceDataset(data, self.codec).as_batch()
        if draw is None:
            return batch
        draws = torch.from_numpy(draws_of(data))
        chosen = draws == int(draw)
        if not bool(chosen.any()):
            held = sorted(set(draws.tolist()))
            raise ValueError(f"{data.path}: no sequence of draw {draw}; the file holds draws {held}")
        return {k: v[chosen] for k, v in batch.items()}

    def val_ers_dataloader(self) -> DataLoader:
        """The ERS validation split (what ``callbacks.ERSEvaluation`` scores)."""
        return self._loader(self.val_ers_data, shuffle=False)

    def setup(self, stage: str | None = None) -> None:
        _ = self.train_data
        if stage in (None, "fit", "validate"):
            self._val = self._load_like_train(self.val_path) if self.val_path else self._train
        if stage == "fit" and self.val_ers_path is not None:
            _ = self.val_ers_data  # fail now, not at the first ERS validation
        if stage == "fit" and self.validate_test_on_fit and self.test_path is not None:
            self._test = self._load_like_train(self.test_path)  # fail now, not after training
        if stage in (None, "test"):
            if self.test_path is None:
                raise ValueError("data.test_path is not set: trainer.test needs ERS test sequences")
            self._test = self._load_like_train(self.test_path)

    def _loader(self, data: SequenceData, shuffle: bool) -> DataLoader:
        ds = SequenceDataset(data, self.codec)
        bs = self.batch_size or len(ds)
        return DataLoader(ds, batch_size=bs, shuffle=shuffle, num_workers=self.num_workers)

    def train_dataloader(self) -> DataLoader:
        return self._loader(self.train_data, shuffle=self.batch_size is not None)

    def val_dataloader(self) -> DataLoader:
        if self._val is None:
            self.setup("validate")
        return self._loader(self._val, shuffle=False)

    def test_dataloader(self) -> DataLoader:
        if self._test is None:
            self.setup("test")
        return self._loader(self._test, shuffle=False)

"""Checkpoint writes that a kill cannot half-finish."""

from __future__ import annotations

import hashlib
import os
from typing import Any

import torch
from lightning.fabric.plugins.io.torch_io import TorchCheckpointIO

from pvmdnn.atomic import atomic_open


class AtomicCheckpointIO(TorchCheckpointIO):
    """Writes each checkpoint to a temporary file in the target folder, fsyncs, then renames.

    ``os.replace`` within one folder is atomic, so a process killed while saving leaves the
    previous checkpoint of that name intact (and at worst a stray ``.*.tmp`` file). Use it as a
    Trainer plugin: ``trainer.plugins: [{class_path: pvmdnn.checkpointing.AtomicCheckpointIO}]``.
    """

    def save_checkpoint(
        self, checkpoint: dict[str, Any], path: str | os.PathLike, storage_options: Any | None = None
    ) -> None:
        if storage_options is not None:
            raise TypeError(f"{type(self).__name__} does not take storage_options, got {storage_options!r}")
        with atomic_open(path, "wb") as f:
            torch.save(checkpoint, f)


def load_weights(model: torch.nn.Module, path: str | os.PathLike) -> dict[str, Any]:
    """Load a checkpoint's weights into ``model`` and return the checkpoint.

    The model's own ``on_load_checkpoint`` runs first, so a checkpoint of a model with other sizes
    is refused with what differs named (:class:`pvmdnn.lightning_module.PVMDNNModule`).

    Raises:
        FileNotFoundError: ``path`` is not a file.
        ValueError: The checkpoint does not fit the model.
    """
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no such checkpoint file")
    checkpoint = torch.load(path, map_location="cpu", weights_only=False)
    hook = getattr(model, "on_load_checkpoint", None)
    if hook is not None:
        hook(checkpoint)
    try:
        model.load_state_dict(checkpoint["state_dict"])
    except RuntimeError as e:
        raise ValueError(f"{path} does not fit the model: {e}") from e
    return checkpoint


def weights_digest(model: torch.nn.Module) -> str:
    """SHA-256 of ``model``'s state dict (names, dtypes, shapes and values): equal for the same weights,
    whatever checkpoint file or path they were loaded from."""
    h = hashlib.sha256()
    for name, tensor in sorted(model.state_dict().items()):
        t = tensor.detach().cpu().contiguous()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.view(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


SIZE_KEYS = ("image_size", "num_joints", "softmax_units", "num_sequences", "visual", "proprio")


def _norm(value: Any) -> Any:
    """Comparable form of a size hyperparameter (dataclasses, tuples and lists alike)."""
    if hasattr(value, "__dataclass_fields__"):
        return {k: _norm(getattr(value, k)) for k in value.__dataclass_fields__}
    if isinstance(value, dict):
        return {k: _norm(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_norm(v) for v in value]
    return value


def size_differences(checkpoint: dict[str, Any], hparams: Any, state_dict: dict[str, torch.Tensor]) -> list[str]:
    """What makes ``checkpoint`` unfit for a model of ``hparams`` and ``state_dict``: one line per size
    hyper-parameter (:data:`SIZE_KEYS`) or tensor shape that differs."""
    saved = checkpoint.get("hyper_parameters", {})
    diffs = [
        f"{k}: checkpoint {saved[k]!r}, this model {hparams[k]!r}"
        for k in SIZE_KEYS
        if k in saved and k in hparams and _norm(saved[k]) != _norm(hparams[k])
    ]
    return diffs + [
        f"{k}: checkpoint shape {tuple(v.shape)}, this model {tuple(state_dict[k].shape)}"
        for k, v in checkpoint.get("state_dict", {}).items()
        if k in state_dict and state_dict[k].shape != v.shape
    ]

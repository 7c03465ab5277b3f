"""Small helpers shared by the callbacks: when to run, where figures go."""

from __future__ import annotations

import lightning as L
import torch

from pvmdnn.evaluation import outside_inference_mode


def validation_count(trainer: L.Trainer) -> int:
    """How many validation epochs have ended, this one included, derived from the trainer's state.

    With ``check_val_every_n_epoch = n`` validation ends epochs n, 2n, ...: the count is
    ``(current_epoch + 1) // n``, so it survives a resume. With ``check_val_every_n_epoch = None``
    (validation every ``val_check_interval`` batches) it is ``global_step // val_check_batch``.
    """
    period = getattr(trainer, "check_val_every_n_epoch", 1)
    if period:
        return (trainer.current_epoch + 1) // period
    return trainer.global_step // max(int(trainer.val_check_batch), 1)


def due(trainer: L.Trainer, every_n_epochs: int) -> bool:
    """True on every ``every_n_epochs``-th validation epoch (never during the sanity check).

    The period counts validation epochs, not training epochs: with ``check_val_every_n_epoch: 50``
    and ``every_n_epochs: 2`` a callback runs after epochs 100, 200, ...
    """
    return not trainer.sanity_checking and validation_count(trainer) % every_n_epochs == 0


def figure_writers(trainer: L.Trainer) -> list:
    """The loggers' experiment objects that can take images and figures (e.g. a SummaryWriter)."""
    return [lg.experiment for lg in trainer.loggers if hasattr(getattr(lg, "experiment", None), "add_figure")]


def whole_set(loader, device: torch.device) -> dict[str, torch.Tensor]:
    """All batches of a loader as one batch (the sets here are small), on ``device``, outside inference mode.

    Scores are then over every sequence whatever ``data.batch_size`` is, not over the first batch only.
    """
    batches = list(loader)
    if not batches:
        raise ValueError("the dataloader is empty: no sequences to evaluate")
    if len(batches) == 1:
        return outside_inference_mode(batches[0], device)
    whole = {k: torch.cat([b[k] for b in batches]) for k in batches[0]}
    return outside_inference_mode(whole, device)


def check_period(name: str, every_n_epochs: int) -> int:
    if every_n_epochs < 1:
        raise ValueError(f"{name}.every_n_epochs must be >= 1, got {every_n_epochs}")
    return every_n_epochs

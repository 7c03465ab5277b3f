"""Small helpers shared by the callbacks: when to run, where figures go."""

from __future__ import annotations

import lightning as L
import torch

from pvmdnn.evaluation import outside_inference_mode


def due(trainer: L.Trainer, every_n_epochs: int) -> bool:
    """True on validation epochs the callback should run on (never during the sanity check)."""
    return not trainer.sanity_checking and (trainer.current_epoch + 1) % every_n_epochs == 0


def figure_writers(trainer: L.Trainer) -> list:
    """The loggers' experiment objects that can take images and figures (e.g. a SummaryWriter)."""
    return [lg.experiment for lg in trainer.loggers if hasattr(getattr(lg, "experiment", None), "add_figure")]


def first_batch(loader, device: torch.device) -> dict[str, torch.Tensor]:
    """The first batch of a loader, on ``device`` and outside inference mode."""
    return outside_inference_mode(next(iter(loader)), device)


def check_period(name: str, every_n_epochs: int) -> int:
    if every_n_epochs < 1:
        raise ValueError(f"{name}.every_n_epochs must be >= 1, got {every_n_epochs}")
    return every_n_epochs

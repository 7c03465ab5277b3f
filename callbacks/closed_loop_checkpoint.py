"""The best checkpoint among the epochs trained in pure closed loop."""

from __future__ import annotations

from typing import Any

import lightning as L
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.utilities import rank_zero_warn


def _teacher_forced(module: L.LightningModule) -> bool:
    """Whether this epoch's training inputs were part target (β > 0, ``current_teacher_forcing``)."""
    beta = getattr(module, "current_teacher_forcing", None)
    return beta is not None and beta() > 0


class ClosedLoopCheckpoint(ModelCheckpoint):
    """A :class:`ModelCheckpoint` that ranks only the epochs trained with β = 0.

    While teacher forcing is on, the fed-back inputs are ``β · target + (1 - β) · prediction``, so the
    training loss of those epochs is measured on easier inputs than the paper's closed loop and can be
    lower than that of any closed-loop epoch: a plain ``ModelCheckpoint(monitor="train/loss")`` may then
    keep a half-trained, teacher-forced network as "best" (it happened with ``teacher_forcing_epochs``
    at half of 3600 epochs, docs/results.md). This callback does nothing while β > 0 and behaves as
    ``ModelCheckpoint`` (same arguments) from the first closed-loop epoch on. The configs monitor
    ``train/epoch_loss``, the mean over the epoch's batches: the last batch's ``train/loss`` (what a
    per-step metric holds at the epoch's end) depends on which sequences that batch drew and on its
    training aids' draws, and picked one epoch (327) in three different quick.yaml runs
    (docs/results.md). If every epoch of a
    fit was teacher-forced it has saved nothing and says so.
    """

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, *args: Any, **kwargs: Any) -> None:
        if not _teacher_forced(pl_module):
            super().on_train_batch_end(trainer, pl_module, *args, **kwargs)

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._closed_loop_epochs = 0  # of this fit, counted for the warning in on_train_end
        super().on_train_start(trainer, pl_module)

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not _teacher_forced(pl_module):
            self._closed_loop_epochs += 1
            super().on_train_epoch_end(trainer, pl_module)

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not _teacher_forced(pl_module):
            super().on_validation_end(trainer, pl_module)

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if self._closed_loop_epochs == 0 and self.save_top_k != 0 and not self.best_model_path:
            rank_zero_warn(
                f"ClosedLoopCheckpoint saved no checkpoint: all {trainer.current_epoch} epochs trained with "
                "teacher forcing on (β > 0); set model.teacher_forcing_epochs below trainer.max_epochs, "
                "or use last.ckpt"
            )
        super().on_train_end(trainer, pl_module)

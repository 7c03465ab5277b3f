"""Warn loudly when ``trainer.max_time`` ends training before the configured epochs."""

from __future__ import annotations

import lightning as L
from lightning.pytorch.callbacks import Timer
from lightning.pytorch.utilities import rank_zero_warn


class ScheduleCutWarning(L.Callback):
    """A safety stop must not pass silently: the schedule is written in epochs, not minutes.

    A config's learning-rate cosine and teacher-forcing ramp are written for ``trainer.max_epochs``;
    ``trainer.max_time`` is only a safety stop. If the clock ends training first, the model is not
    the one the config describes (a slower or busier machine gives another model), so this callback
    warns at the end of training with the epochs trained against the epochs configured, and logs
    ``train/schedule_completed`` (1 or 0) where a logger is attached.
    """

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        planned = trainer.max_epochs
        trained = trainer.current_epoch
        if trainer.sanity_checking or planned is None or planned < 0 or trainer.interrupted:
            return
        if trained < planned:
            timers = [cb for cb in trainer.callbacks if isinstance(cb, Timer)]
            limit = f" ({timers[0]._duration:.0f} s)" if timers and timers[0]._duration else ""
            rank_zero_warn(
                f"TRAINING WAS CUT SHORT: {trained} of the configured {planned} epochs ran before "
                f"trainer.max_time{limit} stopped it, so the learning-rate schedule and the closed-loop phase did "
                "not finish and the model depends on this machine's speed. Raise trainer.max_time (or set it to null) "
                "to train the configured schedule."
            )
        if trainer.logger is not None:
            trainer.logger.log_metrics({"train/schedule_completed": float(trained >= planned)}, trainer.global_step)

"""Fit the epoch-based schedule (cosine, teacher forcing) into the trainer's ``max_time``."""

from __future__ import annotations

import math
from typing import Any

import lightning as L
from lightning.pytorch.callbacks import Timer
from lightning.pytorch.utilities import rank_zero_info
from torch.optim.lr_scheduler import CosineAnnealingLR


def planned_epochs(epochs_done: int, seconds_per_epoch: float, seconds_left: float, max_epochs: int) -> int:
    """How many epochs a run can train in all: those done plus those that fit in the time left.

    ``epochs_done + floor(seconds_left / seconds_per_epoch)``, at most ``max_epochs``; ``epochs_done``
    (stop now) when no whole epoch fits.
    """
    if not seconds_per_epoch > 0 or not math.isfinite(seconds_per_epoch):
        return max_epochs
    more = math.floor(max(seconds_left, 0.0) / seconds_per_epoch)
    return max(epochs_done, min(max_epochs, epochs_done + more))


def _stretch_cosine(scheduler: CosineAnnealingLR, T_max: int) -> None:
    """Set a cosine's length and its learning rates to the closed form at its current epoch under it.

    ``lr = eta_min + (base_lr - eta_min) (1 + cos(π · last_epoch / T_max)) / 2``. The scheduler has
    already stepped for the next epoch when ``on_train_epoch_end`` runs, and its own chained update
    would carry an earlier plan's value on and miss ``eta_min`` at the new end, so the learning rate
    is set here outright (a change of plan moves it by the difference of the two cosines there).
    """
    scheduler.T_max = T_max
    progress = min(scheduler.last_epoch, T_max) / T_max
    for group, base_lr in zip(scheduler.optimizer.param_groups, scheduler.base_lrs, strict=True):
        group["lr"] = scheduler.eta_min + (base_lr - scheduler.eta_min) * (1 + math.cos(math.pi * progress)) / 2
    scheduler._last_lr = [group["lr"] for group in scheduler.optimizer.param_groups]


class TimeBudgetSchedule(L.Callback):
    """Shrink the schedule so that it ends within ``trainer.max_time``, not wherever the clock stops it.

    A config's schedule is written in epochs: the learning rate's cosine reaches ``eta_min`` at
    ``T_max`` (quick.yaml: ``trainer.max_epochs``) and teacher forcing's β falls to 0 at
    ``model.teacher_forcing_epochs``. Under a time cap a machine slower than the one the config was
    written for stops part way through: with ``configs/quick.yaml`` (900 epochs, β = 0 from epoch
    450) a 2-core machine on a slow hour stopped at epoch 429, before any closed-loop epoch, and
    Experiment 1 was not met (docs/results.md). This callback measures the seconds per epoch
    (validation included) and, from ``warmup_epochs`` on, after every epoch plans the number of
    epochs N that fit into the time left (:func:`planned_epochs`, never more than ``max_epochs``).
    It then sets ``trainer.fit_loop.max_epochs = N`` and scales the cosine's ``T_max`` and
    ``teacher_forcing_epochs`` by N / ``max_epochs`` (quick.yaml: T_max 900 → N, 450 → N/2), so that
    the closed-loop phase and the annealed learning rate both come before the cap. On a machine
    fast enough for ``max_epochs`` nothing changes. Once β has reached 0 the
    closed-loop phase is not moved again, and β > 0 is never switched off retroactively for the
    epoch just trained (``ClosedLoopCheckpoint`` ranks it after this callback).

    The plan is logged as ``train/planned_epochs`` and kept in checkpoints, so a resumed run goes on
    with it; rank 0's plan is broadcast, so every DDP process stops at the same epoch. Without
    ``trainer.max_time`` the callback does nothing. The same config with ``trainer.max_time: null``
    and ``trainer.max_epochs``, the scheduler's ``T_max`` and ``model.teacher_forcing_epochs`` set to
    the final plan trains a similar schedule without the clock (the same one only where the plan
    never changed: each change moves the learning rate onto the new cosine).

    Args:
        warmup_epochs: Epochs trained before the first plan (the first epoch's time is not counted:
            it includes one-off set-up).
        margin: Fraction of ``max_time`` kept free at the plan's end (epochs vary; a validation epoch
            costs more than the mean), so the plan, not the clock, ends training.
    """

    def __init__(self, warmup_epochs: int = 10, margin: float = 0.03) -> None:
        if warmup_epochs < 2:
            raise ValueError(f"TimeBudgetSchedule.warmup_epochs must be >= 2, got {warmup_epochs}")
        if not 0.0 <= margin < 1.0:
            raise ValueError(f"TimeBudgetSchedule.margin must be in [0, 1), got {margin}")
        self.warmup_epochs, self.margin = warmup_epochs, margin
        self.planned: int | None = None  # N, once planned
        self.teacher_forcing_epochs: int | None = None  # the closed-loop phase's start under the plan
        self._timer: Timer | None = None

    # -- set-up ---------------------------------------------------------------------------------------
    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        timers = [cb for cb in trainer.callbacks if isinstance(cb, Timer)]
        self._timer = timers[0] if timers and timers[0].time_remaining() is not None else None
        self._reference: tuple[int, float] | None = None  # (epochs done, seconds elapsed) at the first epoch's end
        if self._timer is None:
            rank_zero_info("TimeBudgetSchedule: no trainer.max_time, the schedule stays as configured")
            return
        max_epochs = trainer.max_epochs
        if max_epochs is None or max_epochs < 1:
            raise ValueError(
                f"TimeBudgetSchedule needs trainer.max_epochs >= 1 (the schedule's length), got {max_epochs}"
            )
        for config in trainer.lr_scheduler_configs:
            if not isinstance(config.scheduler, CosineAnnealingLR) or config.interval != "epoch":
                raise ValueError(
                    "TimeBudgetSchedule scales the T_max of a cosine stepped once an epoch (torch.optim."
                    f"lr_scheduler.CosineAnnealingLR); model.lr_scheduler is {type(config.scheduler).__name__}"
                    f" stepped every {config.interval}"
                )
        if not hasattr(self, "_max_epochs"):  # the config's, kept over a resume (load_state_dict sets them)
            self._max_epochs = max_epochs
            self._teacher_forcing_epochs = getattr(pl_module, "teacher_forcing_epochs", None)
            self._t_max = [config.scheduler.T_max for config in trainer.lr_scheduler_configs]
        elif not hasattr(self, "_t_max"):  # a checkpoint from before configured_T_max was kept: the restored
            # cosine is the configured one scaled by planned / max_epochs, to within rounding (unplanned: itself)
            scale = self._max_epochs / self.planned if self.planned else 1.0
            self._t_max = [round(config.scheduler.T_max * scale) for config in trainer.lr_scheduler_configs]
        if self.planned is not None:  # resumed: go on with the checkpoint's plan
            self._apply(trainer, pl_module, self.planned, self.teacher_forcing_epochs)

    # -- planning -------------------------------------------------------------------------------------
    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if self._timer is None:
            return
        done, elapsed = trainer.current_epoch + 1, self._timer.time_elapsed("train")
        if self._reference is None:
            self._reference = (done, elapsed)
            return
        if done < self.warmup_epochs:
            return
        per_epoch = (elapsed - self._reference[1]) / (done - self._reference[0])
        left = self._timer.time_remaining("train")
        reserve = self.margin * (elapsed + left)  # of the whole budget, so the plan's end keeps it too
        planned = planned_epochs(done, per_epoch, left - reserve, self._max_epochs)
        planned = int(trainer.strategy.broadcast(planned, src=0))
        tf_epochs = self._closed_loop_start(trainer.current_epoch, planned, pl_module)
        if (planned, tf_epochs) != (self.planned, self.teacher_forcing_epochs):
            if self.planned is None or abs(planned - self.planned) >= max(1, self.planned // 20):
                rank_zero_info(
                    f"TimeBudgetSchedule: {per_epoch:.2f} s an epoch, {left:.0f} s left: {planned} epochs in all"
                    f" (configured {self._max_epochs}), teacher forcing until epoch {tf_epochs}"
                )
            self._apply(trainer, pl_module, planned, tf_epochs)
        pl_module.log("train/planned_epochs", float(planned), on_epoch=True, on_step=False, sync_dist=True)

    def _closed_loop_start(self, epoch: int, planned: int, pl_module: L.LightningModule) -> int | None:
        """``teacher_forcing_epochs`` under a plan of ``planned`` epochs, ``epoch`` having just been trained."""
        current = getattr(pl_module, "teacher_forcing_epochs", None)
        if self._teacher_forcing_epochs is None or current is None or current <= epoch:
            return current  # no teacher forcing, or β = 0 already: the closed-loop phase stays where it began
        scaled = round(self._teacher_forcing_epochs * planned / self._max_epochs)
        return max(epoch + 1, scaled)  # β of the epoch just trained stays > 0, as it was

    def _apply(self, trainer: L.Trainer, pl_module: L.LightningModule, planned: int, tf_epochs: int | None) -> None:
        self.planned, self.teacher_forcing_epochs = planned, tf_epochs
        trainer.fit_loop.max_epochs = planned
        for config, t_max in zip(trainer.lr_scheduler_configs, self._t_max, strict=True):
            scaled = max(1, round(t_max * planned / self._max_epochs))  # t_max itself where the plan is the config
            if scaled != config.scheduler.T_max:
                _stretch_cosine(config.scheduler, scaled)
        if tf_epochs is not None:
            pl_module.teacher_forcing_epochs = tf_epochs

    # -- checkpoints ----------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        state = {"planned": self.planned, "teacher_forcing_epochs": self.teacher_forcing_epochs}
        if hasattr(self, "_max_epochs"):
            state |= {
                "max_epochs": self._max_epochs,
                "configured_teacher_forcing_epochs": self._teacher_forcing_epochs,
                "configured_T_max": self._t_max,
            }
        return state

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.planned, self.teacher_forcing_epochs = state_dict["planned"], state_dict["teacher_forcing_epochs"]
        if "max_epochs" in state_dict:
            self._max_epochs = state_dict["max_epochs"]
            self._teacher_forcing_epochs = state_dict["configured_teacher_forcing_epochs"]
            if "configured_T_max" in state_dict:  # missing before commit 82d9781: on_train_start rebuilds it
                self._t_max = state_dict["configured_T_max"]

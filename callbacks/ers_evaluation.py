"""A cheap ERS run each validation epoch on the ERS validation split, scored as ``trainer.test`` scores."""

from __future__ import annotations

import lightning as L
import torch

from callbacks._common import check_period, due, whole_set
from pvmdnn import scoring
from pvmdnn.ers import ERSConfig
from pvmdnn.evaluation import CONDITIONS


class ERSEvaluation(L.Callback):
    """Experiment 2 on a few ERS validation sequences, with the model's own ERS settings.

    Runs the model's ``ers_config`` (its layers, start layers, subspaces, intentions, proposals) and
    its ``recognition_layers`` through the code of ``trainer.test``
    (:func:`~pvmdnn.scoring.ers_scores`), on the DataModule's ERS validation
    split (``val_ers_dataloader``), never on the test split. ``window``, ``iterations`` and ``lr``, when
    given, replace the model's (cheaper settings for a check during training); the rest is the model's.

    Logs ``val/ers/<condition>/{vision_mse, joint_rmse_deg, recognition_acc, gesture_type_acc}``.

    Args:
        every_n_epochs: Run on every n-th validation epoch.
        num_sequences: Validation sequences used (from the start of the split).
        steps: ERS time steps per sequence (``None``: the model's ``test_steps``).
        window: Window W (``None``: the model's).
        iterations: Adam updates per step (``None``: the model's).
        lr: Adam learning rate (``None``: the model's).
        conditions: Conditions scored (default all four).
    """

    def __init__(
        self,
        every_n_epochs: int = 1,
        num_sequences: int = 1,
        steps: int | None = 60,
        window: int | None = None,
        iterations: int | None = None,
        lr: float | None = None,
        conditions: list[str] | None = None,
    ) -> None:
        self.every_n_epochs = check_period("ERSEvaluation", every_n_epochs)
        if num_sequences < 1:
            raise ValueError(f"ERSEvaluation.num_sequences must be >= 1, got {num_sequences}")
        if steps is not None and steps < 1:
            raise ValueError(f"ERSEvaluation.steps must be >= 1 or null, got {steps}")
        self.num_sequences = num_sequences
        self.steps = steps
        given = {"window": window, "iterations": iterations, "lr": lr}
        self.overrides = {k: v for k, v in given.items() if v is not None}
        ERSConfig(**self.overrides)  # checks them now, not at the first validation epoch
        self.conditions = list(conditions or CONDITIONS)
        unknown = [c for c in self.conditions if c not in CONDITIONS]
        if unknown:
            raise ValueError(f"ERSEvaluation.conditions: unknown {unknown}; expected some of {list(CONDITIONS)}")

    def config_for(self, pl_module: L.LightningModule) -> ERSConfig:
        """The model's ERS settings with this callback's overrides."""
        return pl_module.ers_config.replace(**self.overrides)

    def on_validation_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not due(trainer, self.every_n_epochs):
            return
        dm = trainer.datamodule
        if not hasattr(dm, "val_ers_dataloader"):
            raise TypeError(
                f"callbacks.ERSEvaluation needs a DataModule with ERS validation sequences (val_ers_dataloader(), "
                f"e.g. datamodules.SequenceDataModule with val_ers_path); got {type(dm).__name__}"
            )
        val = whole_set(dm.val_ers_dataloader(), pl_module.device)
        val = {k: v[: self.num_sequences] for k, v in val.items()}
        config = self.config_for(pl_module)
        with torch.inference_mode(False):
            net, layers = pl_module.network, pl_module.recognition_layers
            steps = pl_module.test_steps if self.steps is None else self.steps
            train, gestures = dm.training_batch(), dm.sequence_info["gesture"]
            recognition, subspace = scoring.ers_references(net, train, gestures, config, layers, pl_module.device)
            scores = scoring.ers_scores(
                net, pl_module.codec, val, config, self.conditions, steps, recognition, subspace
            )
        for condition, metrics in scores.items():
            for name, value in metrics.items():
                pl_module.log(f"val/ers/{condition}/{name}", value, batch_size=self.num_sequences, sync_dist=True)

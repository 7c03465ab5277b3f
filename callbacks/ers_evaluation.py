"""A cheap ERS run each validation epoch, scored like ``trainer.test`` under ``val/ers/...``."""

from __future__ import annotations

import lightning as L
import torch

from callbacks._common import check_period, due, whole_set
from pvmdnn.ers import ERSConfig
from pvmdnn.evaluation import CONDITIONS, experiment2_scores, outside_inference_mode, recognition_target


class ERSEvaluation(L.Callback):
    """Experiment 2 on a few test sequences with cheaper ERS settings.

    Logs ``val/ers/<condition>/{vision_mse, joint_rmse_deg, recognition_acc, gesture_type_acc}``.

    Args:
        every_n_epochs: Run on every n-th validation epoch.
        num_sequences: Test sequences used (from the start of the test set).
        steps: ERS time steps per sequence (``None``: all).
        window: Window W.
        iterations: Adam updates per step.
        lr: Adam learning rate.
        conditions: Conditions scored (default all four).
    """

    def __init__(
        self,
        every_n_epochs: int = 1,
        num_sequences: int = 1,
        steps: int | None = 60,
        window: int = 10,
        iterations: int = 5,
        lr: float = 0.1,
        conditions: list[str] | None = None,
    ) -> None:
        self.every_n_epochs = check_period("ERSEvaluation", every_n_epochs)
        if num_sequences < 1:
            raise ValueError(f"ERSEvaluation.num_sequences must be >= 1, got {num_sequences}")
        self.num_sequences = num_sequences
        self.steps = steps
        self.config = ERSConfig(window=window, iterations=iterations, lr=lr)
        self.conditions = list(conditions or CONDITIONS)

    def on_validation_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not due(trainer, self.every_n_epochs):
            return
        dm = trainer.datamodule
        test = whole_set(dm.test_dataloader(), pl_module.device)
        test = {k: v[: self.num_sequences] for k, v in test.items()}
        train = outside_inference_mode(dm.training_batch(), pl_module.device)
        with torch.inference_mode(False):
            target = recognition_target(pl_module.network, train, dm.sequence_info["gesture"])
            scores, _ = experiment2_scores(
                pl_module.network, pl_module.codec, test, self.config, target, self.conditions, self.steps
            )
        for condition, metrics in scores.items():
            for name, value in metrics.items():
                pl_module.log(f"val/ers/{condition}/{name}", value, batch_size=self.num_sequences, sync_dist=True)

"""Experiment 1 each validation epoch: closed-loop generation from the learned intentions."""

from __future__ import annotations

import lightning as L

from callbacks._common import check_period, due, figure_writers, whole_set
from pvmdnn.evaluation import generation_scores
from pvmdnn.plotting import frame_grid, joint_figure


class GenerationCheck(L.Callback):
    """From each primitive's learned u^0 and the home-position input, generate in closed loop.

    Logs ``val/gen/vision_mse`` (per pixel), ``val/gen/joint_rmse_deg``, ``val/gen/mean_frame_mse``
    (a predictor that outputs each sequence's mean frame, for scale), an image grid of target vs.
    generated frames and a joint-angle figure.

    Args:
        every_n_epochs: Run on every n-th validation epoch.
        num_pictures: Sequences shown in the image grid and figure.
    """

    def __init__(self, every_n_epochs: int = 1, num_pictures: int = 4) -> None:
        self.every_n_epochs = check_period("GenerationCheck", every_n_epochs)
        self.num_pictures = num_pictures

    def on_validation_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not due(trainer, self.every_n_epochs):
            return
        batch = whole_set(trainer.datamodule.val_dataloader(), pl_module.device)
        scores, rollout = generation_scores(pl_module.network, pl_module.codec, batch)
        for name, value in scores.items():
            pl_module.log(f"val/gen/{name}", value, batch_size=batch["vision"].shape[0], sync_dist=True)
        if trainer.is_global_zero:
            n = self.num_pictures
            names = trainer.datamodule.sequence_info["names"] if hasattr(trainer.datamodule, "sequence_info") else None
            names = [names[i] for i in batch["idxd"][:n].tolist()] if names else None
            for writer in figure_writers(trainer):
                writer.add_image(
                    "val/gen/frames", frame_grid(batch["vision"][:n, 1:], rollout.vision[:n]), trainer.global_step
                )
                fig = joint_figure(batch["joints"][:n, 1:], pl_module.codec.decode(rollout.motor[:n]), names)
                writer.add_figure("val/gen/joints", fig, trainer.global_step)

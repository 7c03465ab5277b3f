"""Callback pieces: the PCA of initial states, when callbacks run, the closed-loop best checkpoint."""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import lightning as L
import numpy as np
import pytest
import torch
from lightning.pytorch.callbacks import ModelCheckpoint

from callbacks import ClosedLoopCheckpoint, ERSEvaluation, GenerationCheck, InitialStatePCA
from callbacks._common import due
from callbacks.initial_state_pca import initial_state_pca, pca_figure, silhouettes_over_time


def test_pca_has_one_point_per_primitive_and_scores_separated_gestures():
    rng = np.random.default_rng(0)
    gestures = ["left"] * 6 + ["right"] * 6 + ["both"] * 4
    centres = {"left": [5, 0, 0, 0], "right": [-5, 0, 0, 0], "both": [0, 5, 0, 0]}
    states = np.array([centres[g] for g in gestures], float) + rng.normal(0, 0.1, (16, 4))
    result = initial_state_pca(states, gestures)
    assert result["points"].shape == (16, 2)
    assert result["explained_variance"].sum() > 0.95
    assert result["silhouette"] > 0.9
    mixed = initial_state_pca(rng.normal(size=(16, 4)), gestures)
    assert mixed["silhouette"] < 0.3
    fig = pca_figure(result, [f"p{i}" for i in range(16)], gestures, "VS")
    assert len(fig.axes[0].collections) == 3  # one scatter per gesture type


def test_pca_silhouette_is_nan_when_undefined():
    assert math.isnan(initial_state_pca(np.eye(3), ["left", "left", "left"])["silhouette"])
    assert initial_state_pca(np.ones((2, 5)), ["a", "b"])["points"].shape == (2, 2)


def test_silhouettes_over_time_score_u0_then_each_later_step():
    rng = np.random.default_rng(1)
    gestures = ["left"] * 6 + ["right"] * 6 + ["both"] * 4
    centres = {"left": [5, 0, 0], "right": [-5, 0, 0], "both": [0, 5, 0]}
    separated = np.array([centres[g] for g in gestures], float)
    noise = rng.normal(size=(16, 3))
    # u^0 carries no gesture type; the run picks it up at u^2 and loses it again at u^3
    internal = np.stack([noise + 0.01, separated + rng.normal(0, 0.1, (16, 3)), rng.normal(size=(16, 3))], 1)
    sil = silhouettes_over_time(noise, internal, gestures, [0, 1, 2, 3, 40])
    assert list(sil) == [0, 1, 2, 3]  # step 40 is past the run's 3 steps
    assert sil[0] == pytest.approx(sil[1], abs=1e-6)  # u^1 = u^0 + a constant
    assert sil[2] > 0.9 and sil[0] < 0.3 and sil[3] < 0.3
    assert sil[0] == pytest.approx(initial_state_pca(noise, gestures)["silhouette"])


def test_callbacks_skip_the_sanity_check_and_follow_their_period():
    trainer = SimpleNamespace(sanity_checking=True, current_epoch=0)
    assert not due(trainer, 1)
    trainer.sanity_checking = False
    assert due(trainer, 1)
    assert [due(SimpleNamespace(sanity_checking=False, current_epoch=e), 3) for e in range(6)] == [
        False,
        False,
        True,
        False,
        False,
        True,
    ]


def test_the_period_counts_validation_epochs_not_training_epochs():
    # validation after epochs 50, 100, 150, 200: every 2nd of them is after epochs 100 and 200
    ends = [e for e in range(200) if (e + 1) % 50 == 0]
    runs = [
        e + 1
        for e in ends
        if due(SimpleNamespace(sanity_checking=False, current_epoch=e, check_val_every_n_epoch=50), 2)
    ]
    assert runs == [100, 200]
    # validation by steps (check_val_every_n_epoch None): every 2nd of the runs after 30, 60, 90, 120 steps
    steps = [30, 60, 90, 120]
    trainer = [
        SimpleNamespace(
            sanity_checking=False, current_epoch=0, check_val_every_n_epoch=None, global_step=s, val_check_batch=30
        )
        for s in steps
    ]
    assert [s for s, t in zip(steps, trainer) if due(t, 2)] == [60, 120]


@pytest.mark.parametrize("cls", [GenerationCheck, InitialStatePCA, ERSEvaluation])
def test_bad_period_is_refused(cls):
    with pytest.raises(ValueError, match="every_n_epochs"):
        cls(every_n_epochs=0)


def test_ers_evaluation_checks_its_ers_settings():
    with pytest.raises(ValueError, match="window"):
        ERSEvaluation(window=0)
    with pytest.raises(ValueError, match="num_sequences"):
        ERSEvaluation(num_sequences=0)


def test_callbacks_score_every_sequence_whatever_the_batch_size(tmp_path):
    """With data.batch_size smaller than the set, the callbacks still see all sequences, in order."""
    import torch

    from callbacks._common import whole_set
    from datamodules import SequenceDataModule
    from datamodules.sequences import save_sequences
    from tests.conftest import smooth_sequences

    vision, motor, joints = smooth_sequences(5, 6, (12, 16))
    path = save_sequences(tmp_path / "d.npz", vision=vision, motor=motor, joints=joints)
    dm = SequenceDataModule(train_path=str(path), batch_size=2)
    dm.setup("fit")
    assert len(list(dm.val_dataloader())) == 3
    batch = whole_set(dm.val_dataloader(), torch.device("cpu"))
    assert batch["vision"].shape == (5, 6, 12, 16)
    assert batch["idxd"].tolist() == [0, 1, 2, 3, 4]
    torch.testing.assert_close(batch["joints"], torch.from_numpy(joints))
    assert not batch["vision"].is_inference()


class _ForcedThenClosed(L.LightningModule):
    """A minimal module whose logged loss is lowest in the teacher-forced epochs (β > 0 before ``closed_from``)."""

    def __init__(self, closed_from: int | None) -> None:
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(1))
        self.closed_from = closed_from

    def current_teacher_forcing(self) -> float:
        return 0.5 if self.closed_from is None or self.current_epoch < self.closed_from else 0.0

    def training_step(self, batch, batch_idx):
        loss = (self.w - 1.0) ** 2 + batch.sum() * 0
        # forced epochs look easier: their logged loss is lower than any closed-loop epoch's
        shown = 1.0 if self.current_teacher_forcing() > 0 else 10.0 + self.current_epoch % 3
        self.log("train/loss", torch.tensor(shown))
        return loss

    def train_dataloader(self):
        return torch.utils.data.DataLoader(torch.zeros(2, 1), batch_size=2)

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.1)


def _fit(tmp_path, module, callback) -> None:
    trainer = L.Trainer(
        default_root_dir=tmp_path, max_epochs=6, logger=False, callbacks=[callback],
        enable_progress_bar=False, enable_model_summary=False, accelerator="cpu",
    )  # fmt: skip
    trainer.fit(module)


def test_closed_loop_checkpoint_ranks_only_epochs_without_teacher_forcing(tmp_path):
    kw = dict(monitor="train/loss", mode="min", save_top_k=1, save_on_train_epoch_end=True, filename="best-{epoch}")
    plain = ModelCheckpoint(dirpath=tmp_path / "plain", **kw)
    _fit(tmp_path, _ForcedThenClosed(closed_from=2), plain)
    assert Path(plain.best_model_path).name == "best-epoch=0.ckpt"  # what a plain ModelCheckpoint keeps
    closed = ClosedLoopCheckpoint(dirpath=tmp_path / "closed", **kw)
    _fit(tmp_path, _ForcedThenClosed(closed_from=2), closed)
    # closed-loop epochs 2..5 log 12, 10, 11, 12: the best is epoch 3, and nothing from epochs 0-1 was saved
    assert Path(closed.best_model_path).name == "best-epoch=3.ckpt"
    assert sorted(p.name for p in (tmp_path / "closed").iterdir()) == ["best-epoch=3.ckpt"]


@pytest.mark.parametrize("closed_from", [None, 6])  # never, or only after the last of the 6 epochs
def test_closed_loop_checkpoint_warns_when_every_epoch_was_teacher_forced(tmp_path, closed_from):
    cb = ClosedLoopCheckpoint(dirpath=tmp_path / "ck", monitor="train/loss", save_on_train_epoch_end=True)
    with pytest.warns(UserWarning, match="all 6 epochs trained with teacher forcing"):
        _fit(tmp_path, _ForcedThenClosed(closed_from=closed_from), cb)
    assert cb.best_model_path == "" and not (tmp_path / "ck").exists()


def test_closed_loop_checkpoint_does_not_warn_after_closed_loop_epochs(tmp_path, recwarn):
    cb = ClosedLoopCheckpoint(dirpath=tmp_path / "ck", monitor="train/loss", save_top_k=0)  # saving off on purpose
    _fit(tmp_path, _ForcedThenClosed(closed_from=0), cb)
    assert not [w for w in recwarn if "ClosedLoopCheckpoint" in str(w.message)]

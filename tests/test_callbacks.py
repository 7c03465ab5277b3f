"""Callback pieces: the PCA of initial states and when callbacks run."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from callbacks import ERSEvaluation, GenerationCheck, InitialStatePCA
from callbacks._common import due
from callbacks.initial_state_pca import initial_state_pca, pca_figure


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

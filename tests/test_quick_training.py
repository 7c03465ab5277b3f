"""Slow: configs/quick.yaml trained for a reduced number of epochs on the 16 simulated primitives."""

from __future__ import annotations

from pathlib import Path

import pytest
from conftest import ROOT, load_script
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator


@pytest.mark.slow
def test_quick_config_losses_fall_and_ers_beats_entrainment(tmp_path):
    cli = load_script("fit").main(
        [
            "--config",
            str(ROOT / "configs" / "quick.yaml"),
            "--trainer.logger.init_args.save_dir",
            str(tmp_path / "runs"),
            "--data.init_args.data_dir",
            str(tmp_path / "data"),
            "--trainer.max_epochs",
            "150",
            "--model.init_args.teacher_forcing_epochs",  # pure closed loop for the last 100 epochs: until
            "50",  # teacher forcing ends, entrainment is the better next-frame predictor
            "--model.init_args.ers.window",
            "10",
            "--model.init_args.ers.iterations",  # quick.yaml's W=10 / 10 iterations, on the first 60 steps
            "10",
            "--model.init_args.test_steps",
            "60",
            "--trainer.enable_progress_bar",
            "false",
        ]
    )
    acc = EventAccumulator(str(Path(cli.trainer.logger.log_dir)))
    acc.Reload()
    loss = [e.value for e in acc.Scalars("train/loss")]
    assert sum(loss[-5:]) / 5 < 0.3 * loss[0], loss[::10]
    gen = [e.value for e in acc.Scalars("val/gen/vision_mse")]
    assert gen[-1] < gen[0], gen
    # The proprioceptive prediction error falls in training and validation. (The closed-loop joint RMSE
    # of val/gen is no signal this early: quick.yaml's generated joints stay near 21° for its first
    # 150 epochs and fall later; on an AMD EPYC the three values were 20.83°, 21.10°, 20.83°.)
    e_p = [e.value for e in acc.Scalars("train/E_P")]
    assert sum(e_p[-5:]) / 5 < 0.6 * sum(e_p[:3]) / 3, e_p[::50]
    val_p = [e.value for e in acc.Scalars("val/E_P")]
    assert val_p[-1] < val_p[0], val_p
    assert acc.Scalars("train/teacher_forcing")[-1].value == 0.0
    m = {k: float(v) for k, v in cli.trainer.callback_metrics.items()}
    # Intention recognition needs error minimisation: ERS on vision recognises, entrainment does not.
    assert m["test/ers_vision/recognition_acc"] > m["test/entrain_vision/recognition_acc"] + 0.1, m
    assert m["test/ers_vision/recognition_acc"] > 2 / 16, m
    assert m["test/ers_vision/vision_mse"] < m["test/entrain_vision/vision_mse"], m

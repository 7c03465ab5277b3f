"""ScheduleCutWarning: a safety stop (trainer.max_time) that cuts the schedule short never passes silently."""

from __future__ import annotations

import json

import pytest
from conftest import load_script, tiny_args


def cut_args(tmp, data_dir, max_epochs: int, max_time: str) -> list[str]:
    callback = {"class_path": "callbacks.ScheduleCutWarning"}
    return tiny_args(
        tmp,
        data_dir,
        "--trainer.max_epochs",
        str(max_epochs),
        "--trainer.max_time",
        max_time,
        "--trainer.check_val_every_n_epoch",
        "1000",
        f"--trainer.callbacks+={json.dumps(callback)}",
        "--test_after_fit",
        "false",
    )


def test_a_run_cut_by_max_time_warns_with_the_epochs_trained(tmp_path, tiny_data_dir):
    with pytest.warns(UserWarning, match=r"TRAINING WAS CUT SHORT: \d+ of the configured 100000 epochs"):
        cli = load_script("fit").main(cut_args(tmp_path, tiny_data_dir, 100000, "00:00:00:03"))
    assert cli.trainer.current_epoch < 100000


def test_a_completed_schedule_does_not_warn(tmp_path, tiny_data_dir, recwarn):
    cli = load_script("fit").main(cut_args(tmp_path, tiny_data_dir, 2, "00:01:00:00"))
    assert cli.trainer.current_epoch == 2
    assert not [w for w in recwarn if "CUT SHORT" in str(w.message)]

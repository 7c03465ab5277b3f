"""TimeBudgetSchedule: the schedule in epochs shrinks to what trainer.max_time lets the machine train."""

from __future__ import annotations

import json
import math

import pytest
import torch
from conftest import load_script, tiny_args
from lightning.pytorch.callbacks import Timer

from callbacks import ClosedLoopCheckpoint, TimeBudgetSchedule
from callbacks.time_budget import planned_epochs


def test_plan_is_the_epochs_done_plus_those_that_fit_in_the_time_left():
    assert planned_epochs(10, 2.0, 100.0, 900) == 60
    assert planned_epochs(10, 2.0, 101.9, 900) == 60  # whole epochs only
    assert planned_epochs(10, 0.01, 100.0, 900) == 900  # never beyond the configured schedule
    assert planned_epochs(10, 2.0, -5.0, 900) == 10  # no time left: stop now
    assert planned_epochs(10, 0.0, 100.0, 900) == 900  # no measurement: keep the configuration
    assert planned_epochs(10, math.nan, 100.0, 900) == 900


@pytest.mark.parametrize("kwargs", [{"warmup_epochs": 1}, {"margin": -0.1}, {"margin": 1.0}])
def test_bad_arguments_are_refused(kwargs):
    with pytest.raises(ValueError, match="TimeBudgetSchedule"):
        TimeBudgetSchedule(**kwargs)


def budget_args(tmp, data_dir, *extra: str, max_time: str = "00:00:00:06", margin: float = 0.25) -> list[str]:
    """configs/tiny.yaml with a schedule of 2000 epochs (β = 0 from 1000) that cannot fit into ``max_time``.

    Validation only every 1000 epochs, so that the epochs cost about the same and the plan is stable.
    """
    callback = {"class_path": "callbacks.TimeBudgetSchedule", "init_args": {"warmup_epochs": 3, "margin": margin}}
    return tiny_args(
        tmp,
        data_dir,
        "--trainer.max_epochs",
        "2000",
        "--trainer.max_time",
        max_time,
        "--trainer.check_val_every_n_epoch",
        "1000",
        "--model.init_args.teacher_forcing_epochs",
        "1000",
        "--model.init_args.lr_scheduler.init_args.T_max",
        "2000",
        f"--trainer.callbacks+={json.dumps(callback)}",
        "--test_after_fit",
        "false",
        *extra,
    )


def the(cls, trainer):
    return next(cb for cb in trainer.callbacks if isinstance(cb, cls))


@pytest.fixture(scope="module")
def budget_run(tmp_path_factory, tiny_data_dir):
    tmp = tmp_path_factory.mktemp("budget")
    return tmp, load_script("fit").main(budget_args(tmp, tiny_data_dir))


def test_the_plan_not_the_clock_ends_training_with_the_schedule_completed(budget_run):
    _, cli = budget_run
    trainer, module = cli.trainer, cli.model
    schedule = the(TimeBudgetSchedule, trainer)
    planned = schedule.planned
    assert planned is not None and 3 < planned < 2000
    # training stopped at the plan's last epoch, within the time cap it kept free
    assert trainer.current_epoch == planned == trainer.max_epochs
    assert the(Timer, trainer).time_elapsed("train") < 6.0
    # the cosine was stretched over the plan: the last epoch's learning rate is near eta_min, not near lr
    scheduler = trainer.lr_scheduler_configs[0].scheduler
    assert scheduler.T_max == planned
    lr_last = trainer.optimizers[0].param_groups[0]["lr"]
    assert lr_last == pytest.approx(0.001, abs=1e-6)  # stepped after the last epoch: the cosine's end
    # β's ramp was scaled to the configured half of the plan of the epoch β reached 0, which later plans no
    # longer move (a machine that slows down after it shrinks the plan, not that phase): its closed-loop phase
    # came, and was ranked
    assert 0.3 * planned <= module.teacher_forcing_epochs < planned
    assert module.current_teacher_forcing() == 0.0
    best = the(ClosedLoopCheckpoint, trainer)
    assert best.best_model_path, "no closed-loop epoch was ranked"
    best_epoch = torch.load(best.best_model_path, weights_only=False)["epoch"]
    assert best_epoch >= module.teacher_forcing_epochs


def test_the_plan_is_logged_and_kept_in_the_checkpoint(budget_run):
    tmp, cli = budget_run
    planned = the(TimeBudgetSchedule, cli.trainer).planned
    assert cli.trainer.callback_metrics["train/planned_epochs"].item() == planned
    last = next((tmp / "runs").rglob("last.ckpt"))
    state = torch.load(last, weights_only=False)["callbacks"]["TimeBudgetSchedule"]
    assert state["planned"] == planned and state["max_epochs"] == 2000
    assert state["configured_teacher_forcing_epochs"] == 1000


def test_a_resumed_run_goes_on_with_the_checkpoints_plan(budget_run, tiny_data_dir, tmp_path):
    tmp, cli = budget_run
    planned = the(TimeBudgetSchedule, cli.trainer).planned
    last = next((tmp / "runs").rglob("last.ckpt"))
    # the same config resumed with a fresh time budget: it does not train on towards 2000 epochs
    again = load_script("fit").main(
        budget_args(tmp_path, tiny_data_dir, "--ckpt_path", str(last), max_time="00:00:01:00")
    )
    assert again.trainer.current_epoch == planned
    assert again.model.teacher_forcing_epochs == cli.model.teacher_forcing_epochs


def test_a_checkpoint_of_an_earlier_version_resumes_and_tests(budget_run, tiny_data_dir, tmp_path):
    """A state written before ``configured_T_max`` was kept (main at 7e51589, run C's) still loads."""
    tmp, cli = budget_run
    planned = the(TimeBudgetSchedule, cli.trainer).planned
    ckpt = torch.load(next((tmp / "runs").rglob("last.ckpt")), weights_only=False)
    del ckpt["callbacks"]["TimeBudgetSchedule"]["configured_T_max"]
    old = tmp_path / "old.ckpt"
    torch.save(ckpt, old)
    again = load_script("fit").main(
        budget_args(tmp_path, tiny_data_dir, "--ckpt_path", str(old), max_time="00:00:01:00")
    )
    assert again.trainer.current_epoch == planned
    # the configured cosine, rebuilt from the plan, is what the resumed run keeps in its own checkpoints
    assert the(TimeBudgetSchedule, again.trainer).state_dict()["configured_T_max"] == [2000]
    metrics = load_script("test").main(
        budget_args(tmp_path, tiny_data_dir, "--ckpt_path", str(old), "--trainer.logger", "false")
    )
    assert any(key.startswith("test/ers_vision/") for key in metrics)


def test_without_max_time_the_schedule_stays_as_configured(tiny_data_dir, tmp_path):
    callback = {"class_path": "callbacks.TimeBudgetSchedule", "init_args": {"warmup_epochs": 2}}
    cli = load_script("fit").main(
        tiny_args(
            tmp_path,
            tiny_data_dir,
            "--trainer.max_epochs",
            "4",
            f"--trainer.callbacks+={json.dumps(callback)}",
            "--test_after_fit",
            "false",
        )
    )
    assert cli.trainer.current_epoch == 4 and the(TimeBudgetSchedule, cli.trainer).planned is None
    assert cli.trainer.lr_scheduler_configs[0].scheduler.T_max == 40 and cli.model.teacher_forcing_epochs == 20


def test_where_the_configured_epochs_fit_nothing_changes(tiny_data_dir, tmp_path):
    """tiny.yaml's cosine is longer than its run (T_max 40, 12 epochs): a plan of all 12 keeps it so."""
    callback = {"class_path": "callbacks.TimeBudgetSchedule", "init_args": {"warmup_epochs": 3}}
    args = ["--trainer.max_epochs", "12", "--trainer.max_time", "00:00:05:00", "--test_after_fit", "false"]
    cli = load_script("fit").main(
        tiny_args(tmp_path, tiny_data_dir, *args, f"--trainer.callbacks+={json.dumps(callback)}")
    )
    assert the(TimeBudgetSchedule, cli.trainer).planned == 12 == cli.trainer.current_epoch
    assert cli.trainer.lr_scheduler_configs[0].scheduler.T_max == 40 and cli.model.teacher_forcing_epochs == 20
    # the learning rate followed tiny.yaml's cosine over 40 epochs: after 12 steps
    expected = 0.001 + (0.01 - 0.001) * (1 + math.cos(math.pi * 12 / 40)) / 2
    assert cli.trainer.optimizers[0].param_groups[0]["lr"] == pytest.approx(expected, rel=1e-6)


def test_a_schedule_without_t_max_is_refused_before_training(tiny_data_dir, tmp_path):
    step_lr = {"class_path": "torch.optim.lr_scheduler.StepLR", "init_args": {"step_size": 10}}
    with pytest.raises(ValueError, match="CosineAnnealingLR.*StepLR"):
        load_script("fit").main(
            budget_args(tmp_path, tiny_data_dir, f"--model.init_args.lr_scheduler={json.dumps(step_lr)}")
        )

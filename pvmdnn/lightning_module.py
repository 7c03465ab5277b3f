"""LightningModule: closed-loop BPTT training of P-VMDNN with E = E_V + E_P, and ``trainer.test``.

The equations are in :mod:`pvmdnn.network`, the training aids in :mod:`pvmdnn.aids` and the Experiment 2
scores in :mod:`pvmdnn.scoring`; this module holds the loss, the optimiser, logging and the test run.
"""

from __future__ import annotations

from typing import Any

import lightning as L
import torch
from lightning.pytorch.cli import LRSchedulerCallable, OptimizerCallable
from lightning.pytorch.utilities import rank_zero_info
from lightning.pytorch.utilities.exceptions import SIGTERMException
from torch import Tensor

from pvmdnn import scoring
from pvmdnn.aids import LrScales, TrainingAids, drop_removed_aids
from pvmdnn.checkpointing import size_differences
from pvmdnn.codec import SoftmaxCodec
from pvmdnn.config import ProprioceptivePathwayConfig, VisualPathwayConfig
from pvmdnn.dynamics import dynamics_named
from pvmdnn.ers import ERSConfig, StateSubspace
from pvmdnn.evaluation import RecognitionTarget, outside_inference_mode
from pvmdnn.network import LOSS_REDUCTIONS, PVMDNN, Rollout, prediction_errors, reduce_errors


class NonFiniteLossError(FloatingPointError):
    """The loss or a gradient became NaN or inf."""


class PVMDNNModule(L.LightningModule):
    """Trains P-VMDNN in the closed-loop manner of Section II.E.

    At each step the network's predictions (V_O^t, P_O^t) are its inputs at t+1; the
    first inputs are the sequence's frame 0 and proprioception 0. The targets are the
    one-step-ahead frames v̄^{t+1}, ȳ^{t+1}. Per sequence, Eq. (5)-(7),

        E = w_V E_V + w_P E_P,  E_V = Σ_t Σ_i (v̄_i^t - v_i^t)^2,  E_P = Σ_t Σ_i ȳ_i^t log(ȳ_i^t / y_i^t),

    (the paper: w_V = w_P = 1); the loss is the mean of E over the batch's sequences, with gradients through the whole
    sequence (BPTT) into kernels, weights, biases and the learned initial states u^0. The training aids
    (``teacher_forcing`` ... ``vision_bias_from_data``) are the arguments of :class:`~pvmdnn.aids.TrainingAids`.

    Args:
        image_size: (H, W) of the frames (linked from the data).
        num_joints: Joints D (linked from the data).
        softmax_units: Softmax units S per joint (linked from the data).
        num_sequences: Training sequences, one u^0 each (linked from the data).
        codec: Keyword arguments of :class:`~pvmdnn.codec.SoftmaxCodec` (linked from the data),
            used to decode predicted softmax codes to angles.
        visual: Visual pathway sizes (Table 1 by default); from Python a mapping of its fields is accepted too.
        proprio: Proprioceptive pathway sizes (Table 1 by default); a mapping too.
        impl: ``"fast"`` or ``"reference"`` implementation of the equations.
        optimizer: Optimizer factory over the parameters (YAML ``class_path``/``init_args``);
            the paper: Adam, lr 0.001.
        lr_scheduler: Optional learning-rate schedule over the optimizer (YAML ``class_path``/``init_args``,
            e.g. ``torch.optim.lr_scheduler.CosineAnnealingLR``), stepped once per epoch. The paper uses none.
        image_log_every_n_epochs: Period of the target-vs-predicted image grid and joint figure.
        ers: ERS settings of ``trainer.test`` (default: the paper's W=30, 50 iterations, lr 0.1); from
            Python a mapping of :class:`~pvmdnn.ers.ERSConfig`'s fields is accepted too.
        test_conditions: Experiment 2 conditions that ``trainer.test`` scores (default all four:
            ``ers_vision``, ``ers_motor``, ``entrain_vision``, ``entrain_motor``).
        test_steps: ERS time steps per test sequence (default: the whole sequence).
        recognition_layers: The layers whose activations ``trainer.test`` compares with the training
            primitives' to recognise the primitive: one list for every condition (default the slow
            layers V_S, P_S), or a mapping modality -> list that scores the ERS and the entrainment
            condition of a modality on the same layers (e.g. ``{vision: [VF, VM, VS], motor: [PF, PM, PS]}``).
        vision_weight: w_V of the training loss (the paper: 1).
        lr_scales: Learning-rate multipliers by parameter name or module prefix (e.g. ``{network.k_v2p: 0.027}``,
            or ``{network.visual: 1.43}`` for every parameter under ``network.visual.``): each key's parameters
            get their own optimizer parameter group at ``scale`` × the optimizer's lr (:class:`~pvmdnn.aids.LrScales`).
        motor_weight: w_P of the training loss (the paper: 1). E_V sums H·W = 3072 pixels per step and E_P
            D·S = 20 softmax units, so with w_P = 1 the vision error dominates every shared weight.
        loss_reduction: ``"sum"`` (the paper's Eq. (5)-(7), the default) or ``"mean"`` (the authors'
            release: E_V averaged over pixels and steps, E_P over steps; :func:`~pvmdnn.network.reduce_errors`).
            ``"mean"`` weighs E_P as ``motor_weight`` = H·W does under ``"sum"``; ERS always sums.
        lateral_timing: ``"paper"`` (the default: P_S^t reads V_S^t, V_S^t reads P_S^{t-1}) or ``"previous"``
            (both read the other slow layer at t-1, as the authors' release does); see :class:`~pvmdnn.network.PVMDNN`.
        dynamics: ``"paper"`` (Eq. (1)-(4), the default) or ``"release"`` (what the authors' TensorFlow release
            computes, :mod:`pvmdnn.dynamics`: u passed between layers, the swapped initial tuple, 1.7159 tanh(2u/3)
            at V_O; implies ``lateral_timing: previous``, needs ``impl: reference``). Networks imported from the
            release (``pvmdnn-import-tf``) run with it.
    """

    def __init__(
        self,
        image_size: tuple[int, int] = (48, 64),
        num_joints: int = 2,
        softmax_units: int = 10,
        num_sequences: int = 16,
        codec: dict[str, Any] | None = None,
        visual: VisualPathwayConfig | None = None,
        proprio: ProprioceptivePathwayConfig | None = None,
        impl: str = "fast",
        optimizer: OptimizerCallable = torch.optim.Adam,
        lr_scheduler: LRSchedulerCallable | None = None,
        image_log_every_n_epochs: int = 50,
        ers: ERSConfig | None = None,
        test_conditions: list[str] | None = None,
        test_steps: int | None = None,
        recognition_layers: list[str] | dict[str, list[str]] | None = None,
        vision_weight: float = 1.0,
        motor_weight: float = 1.0,
        teacher_forcing: float = 0.0,
        teacher_forcing_epochs: int | None = None,
        intention_dropout: float = 0.0,
        pathway_reset: float = 0.0,
        pathway_swap: float = 0.0,
        aid_pathways: str | dict[str, str] = "both",
        slow_state_penalty: float = 0.0,
        lr_scales: dict[str, float] | None = None,
        loss_reduction: str = "sum",
        lateral_timing: str = "paper",
        vision_bias_from_data: bool = False,
        dynamics: str = "paper",
    ) -> None:
        super().__init__()
        if loss_reduction not in LOSS_REDUCTIONS:
            raise ValueError(f"model.loss_reduction must be one of {list(LOSS_REDUCTIONS)}, got {loss_reduction!r}")
        if lateral_timing not in PVMDNN.LATERAL_TIMINGS:
            raise ValueError(
                f"model.lateral_timing must be one of {list(PVMDNN.LATERAL_TIMINGS)}, got {lateral_timing!r}"
            )
        self.loss_reduction = loss_reduction
        if image_log_every_n_epochs < 1:
            raise ValueError(f"model.image_log_every_n_epochs must be >= 1, got {image_log_every_n_epochs}")
        self.save_hyperparameters(ignore=["optimizer", "lr_scheduler"])
        if isinstance(visual, dict):  # e.g. PVMDNNModule(..., visual={"channels": [4, 8, 12]}) from Python
            visual = VisualPathwayConfig(**visual)
        if isinstance(proprio, dict):
            proprio = ProprioceptivePathwayConfig(**proprio)
        dynamics_named(dynamics, key="model.dynamics")  # the one check of the name (pvmdnn.dynamics)
        if dynamics != "paper" and impl == "fast":
            raise ValueError(f"model.dynamics {dynamics!r} runs on model.impl 'reference' only, got impl 'fast'")
        sizes = (image_size, num_joints, softmax_units, num_sequences)
        self.network = PVMDNN(*sizes, visual, proprio, impl, lateral_timing, dynamics)
        codec = dict(codec or {})
        codec.setdefault("units", softmax_units)
        self.codec = SoftmaxCodec(**codec)
        if self.codec.units != softmax_units:
            raise ValueError(f"model.codec has {self.codec.units} units but softmax_units={softmax_units}")
        self.optimizer_factory = optimizer
        self.lr_scheduler_factory = lr_scheduler
        self.image_log_every_n_epochs = image_log_every_n_epochs
        if isinstance(ers, dict):  # e.g. PVMDNNModule(..., ers={"window": 10}) from Python
            ers = ERSConfig.from_mapping(ers)  # the flat layout of earlier versions too
        if ers is not None and not isinstance(ers, ERSConfig):
            raise TypeError(f"model.ers must be an ERSConfig or a mapping of its fields, got {type(ers).__name__}")
        self.ers_config = ers or ERSConfig()
        self.test_conditions, self.test_steps, self.recognition_layers = scoring.check_test_settings(
            test_conditions, test_steps, recognition_layers
        )
        for key, w in (("vision_weight", vision_weight), ("motor_weight", motor_weight)):
            if not (w >= 0 and w < float("inf")):
                raise ValueError(f"model.{key} must be a finite number >= 0, got {w}")
        self.vision_weight, self.motor_weight = float(vision_weight), float(motor_weight)
        self.aids = TrainingAids.from_hparams(self.hparams)
        self.lr_scales = LrScales(lr_scales, (n for n, _ in self.named_parameters()))
        # the recognition targets and the ers.extensions subspace, from the training sequences at test start
        self._recognition: dict[str, RecognitionTarget] | None = None
        self._subspace: StateSubspace | None = None
        self._test_rows = scoring.TestRows()

    @classmethod
    def from_datamodule(cls, datamodule: Any, **kwargs: Any) -> PVMDNNModule:
        """A module whose data-decided sizes come from ``datamodule.model_sizes()``.

        ``PVMDNNModule.from_datamodule(dm, ers={"window": 30}, motor_weight=50.0)``: the image size,
        joints, softmax units, number of training sequences and the codec are read from the data (as
        ``scripts/fit.py`` links them), every other argument is given as for the constructor.
        """
        sizes = datamodule.model_sizes()
        clash = sorted(set(sizes) & set(kwargs))
        if clash:
            raise ValueError(f"from_datamodule: {clash} come from the data; do not pass them")
        return cls(**sizes, **kwargs)

    # ------------------------------------------------------------------ the loss, Eq. (5)-(7)
    def initial_states(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """The batch's learned u^0, layer -> (B, *shape), after checking the batch (:meth:`PVMDNN.check_batch`)."""
        self.network.check_batch(batch)
        return self.network.learned_initial_internal(batch["idxd"])

    def closed_loop(self, batch: dict[str, Tensor], record: tuple[str, ...] | str = ()) -> Rollout:
        """The paper's closed loop of ``batch`` from its learned u^0: predictions of frames 1..L-1, (B, L-1, ...)."""
        u0, steps = self.initial_states(batch), batch["vision"].shape[1] - 1
        return self.network.rollout(u0, steps, "closed", batch["vision"], batch["motor"], record)

    def errors(self, batch: dict[str, Tensor], rollout: Rollout) -> tuple[Tensor, Tensor]:
        """(mean E_V, mean E_P) over the batch of ``rollout`` against frames 1..L-1 (``loss_reduction``)."""
        target_v, target_m = batch["vision"][:, 1:], batch["motor"][:, 1:]  # (B, L-1, H, W), (B, L-1, D, S)
        e_v, e_p = prediction_errors(rollout, target_v, target_m)  # (B,) each
        pixels = target_v.shape[2] * target_v.shape[3]
        e_v, e_p = reduce_errors(e_v, e_p, target_v.shape[1], pixels, self.loss_reduction)
        return e_v.mean(), e_p.mean()

    def losses(self, batch: dict[str, Tensor], record: tuple[str, ...] = ()) -> tuple[Rollout, Tensor, Tensor]:
        """(rollout, mean E_V, mean E_P) of a batch in the paper's closed loop (no training aid)."""
        rollout = self.closed_loop(batch, record)
        return (rollout, *self.errors(batch, rollout))

    def weighted_loss(self, e_v: Tensor, e_p: Tensor) -> Tensor:
        """E = w_V E_V + w_P E_P."""
        return self.vision_weight * e_v + self.motor_weight * e_p

    def _check_finite(self, stage: str, **terms: Tensor) -> None:
        for name, value in terms.items():
            if not torch.isfinite(value).all():
                raise NonFiniteLossError(
                    f"{stage}: {name} became {value.item()} at epoch {self.current_epoch}, global step "
                    f"{self.global_step}; stopping (the last good checkpoint is kept). Try a lower "
                    "learning rate or gradient clipping (trainer.gradient_clip_val)."
                )

    # ------------------------------------------------------------------ training and validation
    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        aided = self.aids.rollout(self.network, batch, self.initial_states(batch), self.current_epoch)
        e_v, e_p = self.errors(batch, aided.rollout)
        self._check_finite("train", E_V=e_v, E_P=e_p)
        loss = self.weighted_loss(e_v, e_p)
        bs = batch["vision"].shape[0]
        if aided.penalty is not None:
            loss = loss + aided.penalty
            self.log("train/slow_state_penalty", aided.penalty, batch_size=bs)
        if self.aids.teacher_forcing.beta > 0:
            self.log("train/teacher_forcing", aided.teacher_forcing, batch_size=bs)
        self.log("train/loss", loss, prog_bar=True, batch_size=bs)
        # the mean over the epoch's batches (every training sequence once): what ClosedLoopCheckpoint ranks,
        # not the last batch's train/loss, which the batch's sequences and its aid draws sway
        self.log("train/epoch_loss", loss, on_step=False, on_epoch=True, batch_size=bs, sync_dist=True)
        self.log("train/E_V", e_v, batch_size=bs)
        self.log("train/E_P", e_p, batch_size=bs)
        writer = getattr(self.logger, "experiment", None) if self.logger is not None else None
        if batch_idx == 0 and self.current_epoch % self.image_log_every_n_epochs == 0 and hasattr(writer, "add_image"):
            from pvmdnn.plotting import log_target_vs_predicted

            log_target_vs_predicted(writer, "train", batch, aided.rollout, self.codec, self.global_step)
        return loss

    def current_teacher_forcing(self) -> float:
        """β of this training epoch (:class:`~pvmdnn.aids.TeacherForcing`)."""
        return self.aids.teacher_forcing.at(self.current_epoch)

    def validation_step(self, batch: dict[str, Tensor], batch_idx: int) -> None:
        _, e_v, e_p = self.losses(batch)
        self._check_finite("val", E_V=e_v, E_P=e_p)
        bs = batch["vision"].shape[0]
        self.log("val/loss", self.weighted_loss(e_v, e_p), prog_bar=True, batch_size=bs, sync_dist=True)
        self.log("val/E_V", e_v, batch_size=bs, sync_dist=True)
        self.log("val/E_P", e_p, batch_size=bs, sync_dist=True)

    def on_fit_start(self) -> None:
        if not self.aids.vision_bias_from_data.enabled or self.global_step > 0 or self.trainer.ckpt_path:
            return
        dm = getattr(self.trainer, "datamodule", None)
        if dm is None or not hasattr(dm, "training_batch"):
            raise RuntimeError("model.vision_bias_from_data needs a datamodule with training_batch()")
        self.aids.vision_bias_from_data.apply(self.network, dm.training_batch()["vision"])

    # ------------------------------------------------------------------ Experiment 2 (:mod:`pvmdnn.scoring`)
    def on_test_start(self) -> None:
        dm = getattr(self.trainer, "datamodule", None)
        train = None if dm is None or not hasattr(dm, "training_batch") else dm.training_batch()
        if train is not None:
            train = outside_inference_mode(train, self.device)
        # no training sequences to recognise: recognition scores are NaN
        gestures = None if train is None else dm.sequence_info["gesture"]
        self._recognition, self._subspace = scoring.ers_references(
            self.network, train, gestures, self.ers_config, self.recognition_layers, self.device
        )
        replay = None if train is None else {k: train[k] for k in ("vision", "joints")}
        self._test_rows = scoring.TestRows(replay, self.test_steps, self._recognition, self.ers_config.window)
        self.nan_reasons = self._test_rows.nan_reasons  # metric -> why it is NaN (reported once per test run)

    def test_step(self, batch: dict[str, Tensor], batch_idx: int) -> None:
        """Experiment 2: ERS (visual / proprioceptive PE) and sensory entrainment on the test split.

        Keeps the per-sequence sums of the scores (:class:`~pvmdnn.scoring.TestRows`) of the batch's
        sequences; :meth:`on_test_epoch_end` pools them over every batch and process. Runs with
        gradients even under Lightning's inference mode (inputs are cloned out of it).
        """
        batch = outside_inference_mode(batch)
        if "index" not in batch and self.trainer.world_size > 1:
            raise ValueError(
                "trainer.test under DDP needs each test sequence's dataset position in batch['index'] "
                "(datamodules.SequenceDataset gives it) to leave out the distributed sampler's padding repeats"
            )
        length = batch["vision"].shape[1] - 1
        steps = length if self.test_steps is None else min(self.test_steps, length)
        trainer = self._trainer
        shown = trainer is not None and trainer.progress_bar_callback is not None and trainer.is_global_zero
        bar = scoring.progress_bar(f"ERS, test batch {batch_idx}", steps) if shown else None
        try:

            def progress(t: int, total: int, err: Tensor) -> None:
                if bar is not None:
                    bar.update(1)
                if trainer is not None and trainer.received_sigterm:  # Lightning's SIGTERM handler only sets it
                    raise SIGTERMException(143)  # stop within one ERS time step, not after the batch

            settings = (self.ers_config, self.test_conditions, self.test_steps, self._recognition, self._subspace)
            sums = scoring.ers_sums(self.network, self.codec, batch, *settings, progress)
        finally:
            if bar is not None:
                bar.close()
        index = [int(i) for i in batch["index"]] if "index" in batch else None
        for note in self._test_rows.add(batch, sums, index):
            (rank_zero_info if note == scoring.TestRows.UNLABELLED else self.print)(note)

    def on_test_epoch_end(self) -> None:
        """Logs ``test/<condition>/<metric>`` (:data:`~pvmdnn.evaluation.METRICS`, and ``ers_iterations``,
        the mean Adam updates per step, for ERS) and, over the sequences labelled at every step, the yardsticks
        of :func:`~pvmdnn.evaluation.replay_sums` as ``test/replay/...`` and ``test/primitive_mean/...``. The
        scores pool over every test sequence once: under DDP each process gathers every process's sums
        (:meth:`~pvmdnn.scoring.TestRows.totals`), so they equal those of one process.
        """
        rows = self._test_rows.rows
        if self.trainer.world_size > 1 and torch.distributed.is_available() and torch.distributed.is_initialized():
            gathered: list[list] = [None] * torch.distributed.get_world_size()
            torch.distributed.all_gather_object(gathered, rows)
            rows = [r for part in gathered for r in part]
        for condition, scores in scoring.TestRows.scores(rows).items():
            for name, value in scores.items():
                # every process holds the same value: "max" keeps it exact (a mean of the copies need not)
                self.log(f"test/{condition}/{name}", value, sync_dist=True, reduce_fx="max")
        self._test_rows.rows = []

    # ------------------------------------------------------------------ optimiser and checkpoints
    def configure_optimizers(self) -> torch.optim.Optimizer | dict[str, Any]:
        if self.lr_scales.scales:  # the factory sets every group's lr; LrScales.apply scales the chosen ones
            optimizer = LrScales.apply(self.optimizer_factory(self.lr_scales.groups(self.named_parameters())))
        else:
            optimizer = self.optimizer_factory(self.parameters())
        if self.lr_scheduler_factory is None:
            return optimizer
        scheduler = self.lr_scheduler_factory(optimizer)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "epoch"}}

    def on_before_optimizer_step(self, optimizer: torch.optim.Optimizer) -> None:
        for name, p in self.named_parameters():
            if p.grad is not None and not torch.isfinite(p.grad).all():
                raise NonFiniteLossError(
                    f"train: gradient of {name} is not finite at epoch {self.current_epoch}, global step "
                    f"{self.global_step}; stopping (the last good checkpoint is kept)."
                )

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Never write a checkpoint of a broken model (the previous ones stay as they are)."""
        bad = [k for k, v in checkpoint["state_dict"].items() if v.is_floating_point() and not torch.isfinite(v).all()]
        if bad:
            raise NonFiniteLossError(
                f"refusing to save a checkpoint at epoch {self.current_epoch}: non-finite values "
                f"in {bad[:5]}; the last good checkpoints are kept"
            )

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Refuse a checkpoint of a model with other sizes, naming what differs, or with a removed aid on."""
        drop_removed_aids(dict(checkpoint.get("hyper_parameters", {})), "the checkpoint's hyper-parameters")
        diffs = size_differences(checkpoint, self.hparams, self.state_dict())
        if diffs:
            raise ValueError("the checkpoint was made by a model of other sizes:\n  " + "\n  ".join(diffs))

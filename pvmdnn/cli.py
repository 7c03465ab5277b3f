"""The LightningCLI of the project: YAML configs with class_path/init_args, data-decided sizes linked."""

from __future__ import annotations

from pathlib import Path

from lightning.pytorch.cli import LightningArgumentParser, LightningCLI

# Sizes that the data decides, linked into the model instead of being written twice.
LINKED_SIZES = {
    "image_size": "image_size",
    "num_joints": "num_joints",
    "softmax_units": "softmax_units",
    "num_sequences": "num_sequences",
    "codec_kwargs": "codec",
}


class PVMDNNCLI(LightningCLI):
    """LightningCLI with the data → model links and the run-level options of ``scripts/``.

    Extra top-level keys: ``ckpt_path`` (resume: a path or ``last``) and ``test_after_fit``
    (run ``trainer.test``, the ERS scores, after training). Both are saved with the run's
    config, so a saved ``config.yaml`` can be passed back as ``--config``.

    A softmax codec that the datamodule fitted from the training codes (``codec_source == "fit"``)
    is written into the run's saved config as ``data.init_args.codec_width`` (the model holds it in
    ``model.init_args.codec``, which the link fills and the saved config leaves out), so the
    saved config rebuilds the same codec without fitting, and the checkpoint holds it as the
    model's ``codec`` hyperparameter.

    ``--ckpt_path last`` resumes the newest ``version_*/checkpoints/last.ckpt`` of the configured
    TensorBoard logger (``save_dir``/``name``) and keeps logging into that version; the resumed
    run's config is saved beside the first as ``config.resume<k>.yaml`` (nothing is overwritten).
    """

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("subclass_mode_model", True)
        kwargs.setdefault("subclass_mode_data", True)
        kwargs.setdefault("auto_configure_optimizers", False)
        kwargs.setdefault("run", False)
        super().__init__(*args, **kwargs)

    def add_arguments_to_parser(self, parser: LightningArgumentParser) -> None:
        for source, target in LINKED_SIZES.items():
            parser.link_arguments(f"data.{source}", f"model.init_args.{target}", apply_on="instantiate")
        parser.add_argument(
            "--ckpt_path", type=str | None, default=None, help="Checkpoint to resume from (a path, or 'last' / 'best')."
        )
        parser.add_argument(
            "--test_after_fit",
            type=bool,
            default=True,
            help="Run trainer.test (ERS scores) on the best checkpoint after fitting.",
        )

    def instantiate_classes(self) -> None:
        super().instantiate_classes()
        dm = getattr(self, "datamodule", None)
        if getattr(dm, "codec_source", None) == "fit":
            data = self.config.get("data")
            if data is not None and data.get("init_args") is not None:
                data.init_args.codec_width = float(dm.codec.width)

    def before_instantiate_classes(self) -> None:
        if self.config.get("ckpt_path") != "last":
            return
        logger = self.config.trainer.get("logger")
        init = getattr(logger, "init_args", None) if logger not in (None, True, False) else None
        if init is None or not hasattr(init, "save_dir"):
            return  # no versioned logger to search: Lightning resolves 'last' in the checkpoint folder
        root = Path(init.save_dir) / (init.get("name") or "lightning_logs")
        found = sorted(root.glob("version_*/checkpoints/last.ckpt"), key=lambda p: p.stat().st_mtime)
        if not found:
            raise FileNotFoundError(f"--ckpt_path last: no version_*/checkpoints/last.ckpt under {root}")
        last = found[-1]
        init.version = last.parents[1].name.removeprefix("version_")
        if init.version.isdigit():
            init.version = int(init.version)
        self.config.ckpt_path = str(last)
        k = 1
        while (last.parents[1] / f"config.resume{k}.yaml").exists():
            k += 1
        self.save_config_kwargs["config_filename"] = f"config.resume{k}.yaml"

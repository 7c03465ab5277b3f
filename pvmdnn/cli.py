"""The LightningCLI of the project: YAML configs with class_path/init_args, data-decided sizes linked."""

from __future__ import annotations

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
        parser.add_argument("--ckpt_path", type=str | None, default=None,
                            help="Checkpoint to resume from (a path, or 'last' / 'best').")
        parser.add_argument("--test_after_fit", type=bool, default=True,
                            help="Run trainer.test (ERS scores) on the best checkpoint after fitting.")

"""Train P-VMDNN: ``pvmdnn-fit --config configs/demo.yaml [--config more.yaml] [--key value]``.

Every file the config names (training, validation and, with ``test_after_fit``, the ERS test
sequences) is loaded and checked before the first training step; ``trainer.test`` then scores the
best checkpoint when training ends.
"""

from __future__ import annotations

from pvmdnn.cli import PVMDNNCLI, run_script


def main(args: list[str] | None = None) -> PVMDNNCLI:
    """Train from ``args`` (LightningCLI arguments); returns the CLI (its trainer, model and data)."""
    cli = PVMDNNCLI(args=args, parser_kwargs={"description": __doc__.split("\n\n")[0]})
    test_after = bool(cli.config.get("test_after_fit"))
    if hasattr(cli.datamodule, "validate_test_on_fit"):
        cli.datamodule.validate_test_on_fit = test_after  # a bad test file fails before training, not after
    cli.trainer.fit(cli.model, datamodule=cli.datamodule, ckpt_path=cli.config.get("ckpt_path"))
    if test_after and cli.datamodule.test_path is not None:
        best = cli.trainer.checkpoint_callback.best_model_path if cli.trainer.checkpoint_callback else ""
        results = cli.trainer.test(cli.model, datamodule=cli.datamodule, ckpt_path=best or None, verbose=False)
        if cli.trainer.is_global_zero and results:
            from pvmdnn.commands.test import format_table

            print(format_table(results[0], getattr(cli.model, "nan_reasons", {})))
    return cli


def run() -> None:
    """Console entry point ``pvmdnn-fit``."""
    run_script(main)


if __name__ == "__main__":
    run()

"""Train P-VMDNN: ``python scripts/fit.py --config configs/quick.yaml [--config more.yaml] [--key value]``."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pvmdnn.cli import PVMDNNCLI  # noqa: E402


def main(args: list[str] | None = None) -> PVMDNNCLI:
    cli = PVMDNNCLI(args=args)
    cli.trainer.fit(cli.model, datamodule=cli.datamodule, ckpt_path=cli.config.get("ckpt_path"))
    if cli.config.get("test_after_fit") and cli.datamodule.test_path is not None:
        best = cli.trainer.checkpoint_callback.best_model_path if cli.trainer.checkpoint_callback else ""
        cli.trainer.test(cli.model, datamodule=cli.datamodule, ckpt_path=best or None)  # the first ModelCheckpoint
    return cli


if __name__ == "__main__":
    main()

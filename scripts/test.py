"""ERS scores of a trained model: ``python scripts/test.py --config CONFIG --ckpt_path CKPT``.

Runs ``trainer.test`` (Experiment 2: ERS minimising visual / proprioceptive error and the two
sensory-entrainment baselines on the ERS test sequences) and prints a table.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pvmdnn.cli import PVMDNNCLI  # noqa: E402
from pvmdnn.evaluation import ERS_METRICS, METRICS  # noqa: E402


def format_table(metrics: dict[str, float]) -> str:
    """Conditions as rows, metrics as columns, from ``test/<condition>/<metric>`` keys."""
    rows: dict[str, dict[str, float]] = {}
    for key, value in metrics.items():
        parts = key.split("/")
        if len(parts) == 3 and parts[0] == "test":
            rows.setdefault(parts[1], {})[parts[2]] = float(value)
    columns = (*METRICS, *ERS_METRICS)  # ers_iterations: NaN for entrainment
    header = f"{'condition':<16}" + "".join(f"{m:>18}" for m in columns)
    lines = [header, "-" * len(header)]
    for condition, values in rows.items():
        lines.append(f"{condition:<16}" + "".join(f"{values.get(m, float('nan')):>18.4f}" for m in columns))
    return "\n".join(lines)


def main(args: list[str] | None = None) -> dict[str, float]:
    cli = PVMDNNCLI(args=args, save_config_callback=None)  # scoring a checkpoint saves no config
    ckpt = cli.config.get("ckpt_path")
    if ckpt is None:
        raise SystemExit("scripts/test.py needs --ckpt_path (a checkpoint written by scripts/fit.py)")
    if not Path(ckpt).is_file():
        raise SystemExit(f"--ckpt_path {ckpt}: no such checkpoint file")
    results = cli.trainer.test(cli.model, datamodule=cli.datamodule, ckpt_path=ckpt, verbose=False)
    metrics = results[0] if results else {}
    if cli.trainer.is_global_zero:
        print(format_table(metrics))
    return metrics


if __name__ == "__main__":
    main()

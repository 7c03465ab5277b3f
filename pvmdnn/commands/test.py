"""ERS scores of a trained model: ``pvmdnn-test --config RUN/config.yaml --ckpt_path best`` (or ``--pretrained quick``).

Runs ``trainer.test`` (Experiment 2: ERS minimising visual / proprioceptive error and the two
sensory-entrainment baselines on the ERS test sequences) and prints a table. The test file is
checked before the weights are loaded; nothing is written (no logger) unless ``--trainer.logger``
is given.
"""

from __future__ import annotations

import math

from pvmdnn.cli import PVMDNNCLI, run_script
from pvmdnn.evaluation import ERS_METRICS, METRICS, cross_modal_ratios
from pvmdnn.pretrained import expand_pretrained


def format_table(metrics: dict[str, float], notes: dict[str, str] | None = None) -> str:
    """Conditions as rows, metrics as columns, from ``test/<condition>/<metric>`` keys.

    ``-``: not measured for that row (the yardsticks are not recognised). ``notes`` (metric -> reason)
    adds one line under the table for each metric that is NaN somewhere.
    """
    rows: dict[str, dict[str, float]] = {}
    for key, value in metrics.items():
        parts = key.split("/")
        if len(parts) == 3 and parts[0] == "test":
            rows.setdefault(parts[1], {})[parts[2]] = float(value)
    columns = (*METRICS, *ERS_METRICS)  # ers_iterations: ERS conditions only
    header = f"{'condition':<16}" + "".join(f"{m:>18}" for m in columns)
    lines = [header, "-" * len(header)]
    for condition, values in rows.items():
        lines.append(
            f"{condition:<16}" + "".join(f"{values[m]:>18.4f}" if m in values else f"{'-':>18}" for m in columns)
        )
    for metric in METRICS:
        if any(math.isnan(v[metric]) for v in rows.values() if metric in v):
            lines.append(f"{metric} is nan: {(notes or {}).get(metric, 'not computed for these conditions')}")
    lines += ratio_lines(rows)
    return "\n".join(lines)


def ratio_lines(rows: dict[str, dict[str, float]]) -> list[str]:
    """The cross-modal ratios under the table, each with what it means; nothing where a condition is missing."""
    r = cross_modal_ratios(rows)
    said = {
        "vision_to_joints": ("joints recalled from vision", "ERS on vision", "visual entrainment", "joint RMSE"),
        "joints_to_frames": (
            "frames recalled from the joints",
            "ERS on the joints",
            "proprioceptive entrainment",
            "frame MSE",
        ),
    }
    out = []
    for key, (what, ers, entrain, metric) in said.items():
        if not math.isnan(r[key]):
            verdict = "better" if r[key] < 1 else "no better"
            out.append(
                f"{what}: ratio {r[key]:.2f}, the {metric} of {ers} over {entrain}'s (below 1, ERS recalls the "
                f"modality it does not observe better than entrainment: here {verdict})"
            )
    if out and "primitive_mean" in rows:
        out.append("primitive_mean, replay: yardsticks told the true primitive of every step (its mean; its recording)")
    return out


def main(args: list[str] | None = None) -> dict[str, float]:
    """Score ``--ckpt_path`` on the config's test sequences; returns ``test/<condition>/<metric>``."""
    args = expand_pretrained(list(args or []))  # --pretrained NAME: the shipped network's run folder
    explicit_logger = any(a.startswith("--trainer.logger") for a in args)
    cli = PVMDNNCLI(
        args=args,
        command="test",
        no_logger=not explicit_logger,  # a scoring run writes no empty runs/.../version_N
        save_config_callback=None,  # scoring a checkpoint saves no config
        parser_kwargs={"description": __doc__.split("\n\n")[0]},
    )
    # Lightning runs the datamodule's setup("test"), which checks the test file, before it loads the weights
    results = cli.trainer.test(cli.model, datamodule=cli.datamodule, ckpt_path=cli.config.ckpt_path, verbose=False)
    metrics = results[0] if results else {}
    if cli.trainer.is_global_zero:
        print(format_table(metrics, getattr(cli.model, "nan_reasons", {})))
    return metrics


def run() -> None:
    """Console entry point ``pvmdnn-test``."""
    run_script(main)


if __name__ == "__main__":
    run()

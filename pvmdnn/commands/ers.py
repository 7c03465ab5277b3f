"""Run one ERS condition on one sequence and draw the paper's Fig. 3 / Fig. 4 analogues.

    pvmdnn-ers --config RUN/config.yaml --ckpt_path best [--condition ers_vision] [--sequence 0]
        [--split test|val] [--npz my.npz] [--window W] [--iterations N] [--lr LR] [--layers ...] [--subspace VS:32]
        [--steps N] [--out DIR] [LightningCLI overrides]

ERS runs with the run's own settings, ``model.init_args.ers`` of its config (the ones
``trainer.test`` scored with), over the run's ``model.init_args.test_steps``; each flag below
overrides one key. Writes ``<out>/fig3_<condition>.png`` (observed vs. predicted frames over
time, joint trajectories, prediction error per step), ``<out>/fig4_<condition>.png`` (PCA of V_S,
P_S and P_F activations during ERS against the training sequences' closed-loop activations) and
``<out>/<condition>.gif`` (observed beside predicted frames). Other arguments go to the
LightningCLI (e.g. ``--data.init_args.data_dir``).
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import torch

from datamodules.sequence_datamodule import SequenceDataset
from datamodules.sequences import load_sequences
from pvmdnn.checkpointing import load_weights
from pvmdnn.cli import PVMDNNCLI, ArgumentParser, UsageError, run_script
from pvmdnn.evaluation import (
    CONDITIONS,
    ers_subspace,
    experiment2_scores,
    generation_scores,
    recognition_nan_reason,
    recognition_targets,
)
from pvmdnn.plotting import ers_figure, representation_pca_figure, save_figure, write_gif
from pvmdnn.pretrained import expand_pretrained

#: ERSConfig keys a flag of the same name overrides.
ERS_FLAGS = (
    "window",
    "iterations",
    "lr",
    "layers",
    "start_layers",
    "subspace",
    "subspace_scale",
    "subspace_prior",
    "start_intentions",
    "proposals",
)


def add_ers_flags(p: argparse.ArgumentParser) -> None:
    """The flags that override one key of the run's ``model.init_args.ers`` each (default: the run's)."""
    g = p.add_argument_group("ERS settings (default: the run's model.init_args.ers; each flag overrides one key)")
    g.add_argument("--window", type=int, default=None, help="window W")
    g.add_argument("--iterations", type=int, default=None, help="Adam updates per time step")
    g.add_argument("--lr", type=float, default=None, help="Adam learning rate")
    g.add_argument("--layers", nargs="+", default=None, help="layers whose U_{t-W} ERS optimises (every condition)")
    g.add_argument(
        "--start_layers",
        nargs="+",
        default=None,
        help="of those, the layers optimised while the window starts at s = 0",
    )
    g.add_argument(
        "--subspace",
        nargs="+",
        default=None,
        metavar="LAYER:K",
        help="layers whose U_{t-W} moves only along the K principal directions of their training states (e.g. VS:32)",
    )
    g.add_argument("--subspace_scale", type=float, default=None, help="step of a direction in standard deviations")
    g.add_argument(
        "--subspace_prior", type=float, default=None, help="weight of the pull towards the nearest training state"
    )
    g.add_argument(
        "--start_intentions",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="start the first windows from a weighted mean of the learned intentions (not neutral)",
    )
    g.add_argument(
        "--proposals",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="let sliding windows jump to the training runs' states that explain them",
    )


def subspace_components(items: list[str]) -> dict[str, int]:
    """``["VS:32", "PS:4"]`` -> ``{"VS": 32, "PS": 4}``."""
    out = {}
    for item in items:
        layer, _, count = item.partition(":")
        if not count.isdigit():
            raise UsageError(f"--subspace {item}: expected LAYER:K with K a positive integer, e.g. VS:32")
        out[layer] = int(count)
    return out


def ers_config_from(base, opts: argparse.Namespace):
    """The run's :class:`~pvmdnn.ers.ERSConfig` with the keys the flags give replaced (validated again)."""
    changes = {k: getattr(opts, k) for k in ERS_FLAGS if getattr(opts, k, None) is not None}
    for key in ("layers", "start_layers"):
        if key in changes:
            changes[key] = tuple(changes[key])
    if "subspace" in changes:
        changes["subspace"] = subspace_components(changes["subspace"])
    return base.replace(**changes)  # an extension flag holds for every condition


def run_name(folder: Path) -> str:
    """``runs/quick/version_3`` -> ``quick/version_3``; any other folder: its name."""
    folder = Path(folder).resolve()
    return f"{folder.parent.name}/{folder.name}" if folder.name.startswith("version_") else folder.name


def parse(argv: list[str] | None) -> tuple[argparse.Namespace, list[str]]:
    p = ArgumentParser(
        prog="pvmdnn-ers",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--config",
        action="append",
        required=True,
        help="required: the run's config.yaml (scripts/fit.py saves it in the run folder); repeat to add overrides",
    )
    p.add_argument(
        "--ckpt_path",
        required=True,
        help="required: a checkpoint file, or 'best' / 'last' of the run whose config.yaml is given",
    )
    p.add_argument(
        "--pretrained", help="a shipped trained network by name (e.g. quick): instead of --config / --ckpt_path"
    )
    p.add_argument("--condition", default="ers_vision", choices=list(CONDITIONS))
    p.add_argument("--sequence", type=int, default=0, help="index of the sequence in the file (default: 0)")
    p.add_argument("--npz", default=None, help="an .npz in the core layout (default: the split's file)")
    p.add_argument("--split", default="test", choices=("test", "val"), help="the ERS test or validation split")
    p.add_argument(
        "--steps", type=int, default=None, help="ERS time steps (default: the run's model.init_args.test_steps)"
    )
    p.add_argument(
        "--out", default=None, help="output folder (default: reports/<run name>/ers, e.g. reports/demo/version_0/ers)"
    )
    add_ers_flags(p)
    return p.parse_known_args(argv)


def main(argv: list[str] | None = None) -> dict:
    """Run the condition; returns its scores (``vision_mse``, ``joint_rmse_deg``, ``recognition_acc``, ...)."""
    opts, rest = parse(expand_pretrained(list(argv or [])))
    configs = [a for c in opts.config for a in ("--config", c)]
    cli = PVMDNNCLI(args=[*configs, "--ckpt_path", opts.ckpt_path, *rest], command="ers", no_logger=True)
    ckpt = Path(cli.config.ckpt_path)
    model, dm = cli.model, cli.datamodule
    if opts.npz:
        data = load_sequences(opts.npz, dm.image_size, dm.num_joints, dm.softmax_units)
    else:
        dm.prepare_data()
        data = dm.split_data(opts.split)
    if not 0 <= opts.sequence < data.num_sequences:
        raise UsageError(f"--sequence {opts.sequence}: {data.path} has {data.num_sequences} sequences")
    config = ers_config_from(model.ers_config, opts)  # before the weights: a bad flag fails at once
    load_weights(model, ckpt)
    model.eval()
    net, codec = model.network, model.codec
    ds = SequenceDataset(data, codec)
    batch = {k: v.unsqueeze(0) for k, v in ds[opts.sequence].items()}
    train = dm.training_batch()
    target = recognition_targets(net, train, dm.sequence_info["gesture"], model.recognition_layers)
    subspace = ers_subspace(net, train, config)
    length = batch["vision"].shape[1] - 1
    steps = min(opts.steps or model.test_steps or length, length)
    start = time.perf_counter()

    def progress(t: int, total: int, err: torch.Tensor) -> None:
        if t % 10 == 0 or t == total - 1:
            rate = (time.perf_counter() - start) / (t + 1)
            print(f"  step {t + 1}/{total}  window error {float(err.mean()):.4g}  ({rate:.2f} s/step)", flush=True)

    print(f"{opts.condition}: {steps} steps, W={config.window}, {config.iterations} iterations, lr {config.lr}")
    scores, results = experiment2_scores(
        net, codec, batch, config, target, [opts.condition], steps, progress, record=("PF",), subspace=subspace
    )
    result = results[opts.condition]
    reason = recognition_nan_reason(batch["labels"], target.get(opts.condition), config.window, steps)
    for name, value in scores[opts.condition].items():
        note = f"  ({reason})" if math.isnan(value) and reason else ""
        print(f"  {name}: {value:.4f}{note}")
    folder = ckpt.parents[1] if ckpt.parent.name == "checkpoints" else Path(str(opts.config[-1])).parent
    out = Path(opts.out) if opts.out else Path("reports") / run_name(folder) / "ers"
    out.mkdir(parents=True, exist_ok=True)
    err = (result.vision_error if CONDITIONS[opts.condition][1] == "vision" else result.motor_error)[0].numpy()
    fig = ers_figure(batch, result, codec, err, f"{opts.condition} on sequence {opts.sequence}")
    save_figure(fig, out / f"fig3_{opts.condition}.png", dpi=110)
    _, train_roll = generation_scores(net, codec, train, record=("VS", "PS", "PF"))
    fig = representation_pca_figure(
        train_roll.activations,
        result.activations,
        dm.sequence_info["names"],
        batch["labels"][0].numpy(),
        f"{opts.condition}: internal representations",
    )
    save_figure(fig, out / f"fig4_{opts.condition}.png", dpi=110)
    side = torch.cat([batch["vision"][0, 1 : steps + 1], result.vision[0, :steps]], dim=-1)
    write_gif(out / f"{opts.condition}.gif", side)
    print(f"wrote {out}/fig3_{opts.condition}.png, fig4_{opts.condition}.png, {opts.condition}.gif")
    return scores[opts.condition]


def run() -> None:
    """Console entry point ``pvmdnn-ers``."""
    run_script(main)


if __name__ == "__main__":
    run()

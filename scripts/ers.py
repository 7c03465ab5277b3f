"""Run one ERS condition on one sequence and draw the paper's Fig. 3 / Fig. 4 analogues.

    python scripts/ers.py --config CONFIG --ckpt_path CKPT [--condition ers_vision] \
        [--sequence 0] [--split test|val] [--npz my.npz] [--window 30 --iterations 50 --lr 0.1] [--layers ...] \
        [--subspace VS:32 [--subspace_prior 1.0]] [--start_intentions] [--proposals] [--steps N] [--out DIR]

Writes ``<out>/fig3_<condition>.png`` (observed vs. predicted frames over time, joint
trajectories, prediction error per step), ``<out>/fig4_<condition>.png`` (PCA of V_S, P_S and
P_F activations during ERS against the training sequences' closed-loop activations) and
``<out>/<condition>.gif`` (observed beside predicted frames). Other arguments go to the
LightningCLI (e.g. ``--data.init_args.data_dir``).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from datamodules.sequence_datamodule import SequenceDataset  # noqa: E402
from datamodules.sequences import load_sequences  # noqa: E402
from pvmdnn.checkpointing import load_weights  # noqa: E402
from pvmdnn.cli import PVMDNNCLI  # noqa: E402
from pvmdnn.ers import ERSConfig  # noqa: E402
from pvmdnn.evaluation import (  # noqa: E402
    CONDITIONS,
    ers_subspace,
    experiment2_scores,
    generation_scores,
    recognition_target,
)
from pvmdnn.plotting import ers_figure, representation_pca_figure, write_gif  # noqa: E402


def parse(argv: list[str] | None) -> tuple[argparse.Namespace, list[str]]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], add_help=True)
    p.add_argument("--condition", default="ers_vision", choices=list(CONDITIONS))
    p.add_argument("--sequence", type=int, default=0, help="index of the sequence in the file")
    p.add_argument("--npz", default=None, help="an .npz in the core layout (default: the split's file)")
    p.add_argument("--split", default="test", choices=("test", "val"), help="the ERS test or validation split")
    p.add_argument("--window", type=int, default=30)
    p.add_argument("--iterations", type=int, default=50)
    p.add_argument("--lr", type=float, default=0.1)
    p.add_argument("--layers", nargs="+", default=None, help="layers whose U_{t-W} ERS optimises (default: all)")
    p.add_argument(
        "--start_layers",
        nargs="+",
        default=None,
        help="of those, the layers optimised while the window starts at the sequence start (default: --layers)",
    )
    p.add_argument(
        "--subspace",
        nargs="+",
        default=None,
        metavar="LAYER:K",
        help="layers whose U_{t-W} moves only along the K principal directions of their training states (e.g. VS:32)",
    )
    p.add_argument("--subspace_scale", type=float, default=1.0, help="step of a direction in standard deviations")
    p.add_argument(
        "--subspace_prior",
        type=float,
        default=0.0,
        help="weight of the pull of those layers towards their nearest training state (0: none)",
    )
    p.add_argument(
        "--start_intentions",
        action="store_true",
        help="start the windows at the sequence start from a weighted mean of the learned intentions (not neutral)",
    )
    p.add_argument(
        "--proposals",
        action="store_true",
        help="let sliding windows jump to the training runs' states that explain them (ers.proposals)",
    )
    p.add_argument("--steps", type=int, default=None, help="ERS time steps (default: the whole sequence)")
    p.add_argument("--out", default="ers_out")
    return p.parse_known_args(argv)


def subspace_components(items: list[str]) -> dict[str, int]:
    """``["VS:32", "PS:4"]`` -> ``{"VS": 32, "PS": 4}``."""
    out = {}
    for item in items:
        layer, _, count = item.partition(":")
        if not count.isdigit():
            raise SystemExit(f"--subspace {item}: expected LAYER:K with K a positive integer, e.g. VS:32")
        out[layer] = int(count)
    return out


def main(argv: list[str] | None = None) -> dict:
    opts, rest = parse(argv)
    cli = PVMDNNCLI(args=rest + ["--test_after_fit", "false"])
    if cli.config.get("ckpt_path") is None:
        raise SystemExit("scripts/ers.py needs --ckpt_path (a checkpoint written by scripts/fit.py)")
    try:
        load_weights(cli.model, cli.config["ckpt_path"])
    except (FileNotFoundError, ValueError) as e:
        raise SystemExit(f"--ckpt_path: {e}") from e
    model, dm = cli.model.eval(), cli.datamodule
    net, codec = model.network, model.codec
    if opts.npz:
        data = load_sequences(opts.npz, dm.image_size, dm.num_joints, dm.softmax_units)
    else:
        data = dm.split_data(opts.split)
    if not 0 <= opts.sequence < data.num_sequences:
        raise SystemExit(f"--sequence {opts.sequence}: the file has {data.num_sequences} sequences")
    ds = SequenceDataset(data, codec)
    batch = {k: v.unsqueeze(0) for k, v in ds[opts.sequence].items()}
    config = ERSConfig(
        window=opts.window,
        iterations=opts.iterations,
        lr=opts.lr,
        **({"layers": tuple(opts.layers)} if opts.layers else {}),
        **({"start_layers": tuple(opts.start_layers)} if opts.start_layers else {}),
        **({"subspace": subspace_components(opts.subspace)} if opts.subspace else {}),
        subspace_scale=opts.subspace_scale,
        subspace_prior=opts.subspace_prior,
        start_intentions=opts.start_intentions,
        proposals=opts.proposals,
    )
    train = dm.training_batch()
    target = recognition_target(net, train, dm.sequence_info["gesture"], layers=("VS", "PS"))
    subspace = ers_subspace(net, train, config)
    steps = opts.steps or batch["vision"].shape[1] - 1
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
    for name, value in scores[opts.condition].items():
        print(f"  {name}: {value:.4f}")
    out = Path(opts.out)
    out.mkdir(parents=True, exist_ok=True)
    err = (result.vision_error if CONDITIONS[opts.condition][1] == "vision" else result.motor_error)[0].numpy()
    ers_figure(batch, result, codec, err, f"{opts.condition} on sequence {opts.sequence}").savefig(
        out / f"fig3_{opts.condition}.png", dpi=110
    )
    _, train_roll = generation_scores(net, codec, train, record=("VS", "PS", "PF"))
    representation_pca_figure(
        train_roll.activations,
        result.activations,
        dm.sequence_info["names"],
        batch["labels"][0].numpy(),
        f"{opts.condition}: internal representations",
    ).savefig(out / f"fig4_{opts.condition}.png", dpi=110)
    side = torch.cat([batch["vision"][0, 1 : steps + 1], result.vision[0, :steps]], dim=-1)
    write_gif(out / f"{opts.condition}.gif", side)
    print(f"wrote {out}/fig3_{opts.condition}.png, fig4_{opts.condition}.png, {opts.condition}.gif")
    return scores[opts.condition]


if __name__ == "__main__":
    main()

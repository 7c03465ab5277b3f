"""Run one ERS condition on one sequence and draw the paper's Fig. 3 / Fig. 4 analogues.

    python scripts/ers.py --config CONFIG --ckpt_path CKPT [--condition ers_vision] \
        [--sequence 0] [--npz my.npz] [--window 30 --iterations 50 --lr 0.1] [--steps N] [--out DIR]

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

import numpy as np  # noqa: E402
import torch  # noqa: E402

from datamodules.sequence_datamodule import SequenceDataset  # noqa: E402
from datamodules.sequences import load_sequences  # noqa: E402
from pvmdnn.cli import PVMDNNCLI  # noqa: E402
from pvmdnn.ers import ERSConfig  # noqa: E402
from pvmdnn.evaluation import CONDITIONS, experiment2_scores, recognition_target  # noqa: E402
from pvmdnn.plotting import plt, write_gif  # noqa: E402


def parse(argv: list[str] | None) -> tuple[argparse.Namespace, list[str]]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], add_help=True)
    p.add_argument("--condition", default="ers_vision", choices=list(CONDITIONS))
    p.add_argument("--sequence", type=int, default=0, help="index of the sequence in the file")
    p.add_argument("--npz", default=None, help="an .npz in the core layout (default: the ERS test set)")
    p.add_argument("--window", type=int, default=30)
    p.add_argument("--iterations", type=int, default=50)
    p.add_argument("--lr", type=float, default=0.1)
    p.add_argument("--steps", type=int, default=None, help="ERS time steps (default: the whole sequence)")
    p.add_argument("--out", default="ers_out")
    return p.parse_known_args(argv)


def load_checkpoint(model: torch.nn.Module, path: str) -> None:
    if not Path(path).is_file():
        raise SystemExit(f"--ckpt_path {path}: no such checkpoint file")
    state = torch.load(path, map_location="cpu", weights_only=False)["state_dict"]
    try:
        model.load_state_dict(state)
    except RuntimeError as e:
        raise SystemExit(f"--ckpt_path {path} does not fit the model of this config: {e}") from e


def fig3(obs: dict, result, codec, error: np.ndarray, title: str, n_frames: int = 10):
    """Observed vs. predicted frames over time, joint trajectories and prediction error."""
    t_max = result.vision.shape[1]
    idx = np.linspace(0, t_max - 1, n_frames).round().astype(int)
    fig = plt.figure(figsize=(1.3 * n_frames, 6.5))
    grid = fig.add_gridspec(4, n_frames, height_ratios=[1, 1, 1.3, 1])
    for j, t in enumerate(idx):
        for row, (img, name) in enumerate(((obs["vision"][0, t + 1], "observed"), (result.vision[0, t], "predicted"))):
            ax = fig.add_subplot(grid[row, j])
            ax.imshow(img.numpy(), cmap="gray", vmin=-1, vmax=1)
            ax.set_xticks([])
            ax.set_yticks([])
            if j == 0:
                ax.set_ylabel(name, fontsize=8)
            if row == 0:
                ax.set_title(f"t={t + 1}", fontsize=7)
    ax = fig.add_subplot(grid[2, :])
    pred = codec.decode(result.motor[0])
    for d in range(pred.shape[-1]):
        (line,) = ax.plot(np.arange(1, t_max + 1), obs["joints"][0, 1 : t_max + 1, d], label=f"joint {d} observed")
        ax.plot(np.arange(1, t_max + 1), pred[:, d], "--", color=line.get_color(), label=f"joint {d} predicted")
    ax.set_ylabel("angle (deg)")
    ax.legend(fontsize=6, ncol=4)
    ax = fig.add_subplot(grid[3, :])
    ax.plot(np.arange(1, t_max + 1), error)
    ax.set_ylabel("PE per step")
    ax.set_xlabel("time step")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def fig4(train_acts: dict, test_acts: dict, train_names: list[str], labels: np.ndarray, title: str):
    """PCA of layer activations: training closed loop (solid) vs. ERS (dashed), per layer."""
    from sklearn.decomposition import PCA

    layers = [k for k in ("VS", "PS", "PF") if k in train_acts]
    fig, axes = plt.subplots(1, len(layers), figsize=(4.5 * len(layers), 4), squeeze=False)
    used = sorted(set(labels[labels >= 0].tolist()))
    for ax, layer in zip(axes[0], layers, strict=True):
        train = train_acts[layer].flatten(2).numpy()  # (N, T, F)
        pca = PCA(2).fit(train.reshape(-1, train.shape[-1]))
        test = pca.transform(test_acts[layer][0].flatten(1).numpy())  # (T', 2)
        for c, p in enumerate(used):
            tr = pca.transform(train[p])
            ax.plot(tr[:, 0], tr[:, 1], "-", color=f"C{c % 10}", label=train_names[p])
            sel = np.where(labels[: len(test)] == p)[0]
            ax.plot(test[sel, 0], test[sel, 1], "--", color=f"C{c % 10}")
        ax.set_title(f"{layer}: training (solid) vs ERS (dashed)", fontsize=9)
        ax.set_xlabel("PC1")
        ax.set_ylabel("PC2")
    axes[0, 0].legend(fontsize=6)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def main(argv: list[str] | None = None) -> dict:
    opts, rest = parse(argv)
    cli = PVMDNNCLI(args=rest + ["--test_after_fit", "false"])
    if cli.config.get("ckpt_path") is None:
        raise SystemExit("scripts/ers.py needs --ckpt_path (a checkpoint written by scripts/fit.py)")
    load_checkpoint(cli.model, cli.config["ckpt_path"])
    model, dm = cli.model.eval(), cli.datamodule
    net, codec = model.network, model.codec
    if opts.npz:
        data = load_sequences(opts.npz, dm.image_size, dm.num_joints, dm.softmax_units)
    else:
        dm.setup("test")
        data = dm._test
    if not 0 <= opts.sequence < data.num_sequences:
        raise SystemExit(f"--sequence {opts.sequence}: the file has {data.num_sequences} sequences")
    ds = SequenceDataset(data, codec)
    batch = {k: v.unsqueeze(0) for k, v in ds[opts.sequence].items()}
    config = ERSConfig(window=opts.window, iterations=opts.iterations, lr=opts.lr)
    train = dm.training_batch()
    target = recognition_target(net, train, dm.sequence_info["gesture"], layers=("VS", "PS"))
    steps = opts.steps or batch["vision"].shape[1] - 1
    start = time.perf_counter()

    def progress(t: int, total: int, err: torch.Tensor) -> None:
        if t % 10 == 0 or t == total - 1:
            rate = (time.perf_counter() - start) / (t + 1)
            print(f"  step {t + 1}/{total}  window error {float(err.mean()):.4g}  ({rate:.2f} s/step)", flush=True)

    print(f"{opts.condition}: {steps} steps, W={config.window}, {config.iterations} iterations, lr {config.lr}")
    scores, results = experiment2_scores(net, codec, batch, config, target, [opts.condition], steps, progress,
                                         record=("PF",))
    result = results[opts.condition]
    for name, value in scores[opts.condition].items():
        print(f"  {name}: {value:.4f}")
    out = Path(opts.out)
    out.mkdir(parents=True, exist_ok=True)
    err = (result.vision_error if CONDITIONS[opts.condition][1] == "vision" else result.motor_error)[0].numpy()
    fig3(batch, result, codec, err, f"{opts.condition} on sequence {opts.sequence}").savefig(
        out / f"fig3_{opts.condition}.png", dpi=110)
    with torch.no_grad():
        train_roll = net.imagine(net.learned_initial_internal(train["idxd"]), train["vision"][:, 0],
                                 train["motor"][:, 0], train["vision"].shape[1] - 1, record=("VS", "PS", "PF"))
    fig4(train_roll.activations, result.activations, dm.sequence_info["names"], batch["labels"][0].numpy(),
         f"{opts.condition}: internal representations").savefig(out / f"fig4_{opts.condition}.png", dpi=110)
    side = torch.cat([batch["vision"][0, 1 : steps + 1], result.vision[0, :steps]], dim=-1)
    write_gif(out / f"{opts.condition}.gif", side)
    print(f"wrote {out}/fig3_{opts.condition}.png, fig4_{opts.condition}.png, {opts.condition}.gif")
    return scores[opts.condition]


if __name__ == "__main__":
    main()

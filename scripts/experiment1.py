"""Experiment 1 of a trained run: mental simulation from the learned intentions, and where they live.

    python scripts/experiment1.py --run runs/quick/version_0 [--ckpt best|last|PATH] [--figure fig.png]

Generates every training primitive in closed loop from its learned initial states u^0 and the home
input, and prints the frame MSE against the mean-frame predictor's (each sequence's mean frame at every
step), the joint RMSE, and the silhouette of the gesture types in the 2-D PCA of the learned u^0 of V_S
and of P_S (Fig. 2c). Cheap: one generation, no ERS. The run's ``config.yaml`` names the data.
``--figure`` writes the recorded frames above the generated ones and the joint angles (Fig. 2a/b).
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import yaml  # noqa: E402

from callbacks.initial_state_pca import initial_state_pca  # noqa: E402
from pvmdnn.cli import find_checkpoint, run_script, upgrade_run_config  # noqa: E402
from pvmdnn.evaluation import generation_scores  # noqa: E402
from pvmdnn.lightning_module import PVMDNNModule  # noqa: E402


def datamodule_of(config_path: Path):
    """The DataModule a run's saved config names (``data.class_path`` / ``init_args``)."""
    config = yaml.safe_load(config_path.read_text())
    upgrade_run_config(config, str(config_path))
    data = config["data"]
    module, _, name = data["class_path"].rpartition(".")
    args = dict(data.get("init_args") or {})
    return getattr(importlib.import_module(module), name)(**args)


def generation_figure(train: dict, rollout, codec, names, num_frames: int = 10):
    """Recorded (upper) and generated (lower) frames of every primitive, and its joint angles."""
    import matplotlib.pyplot as plt

    from pvmdnn.plotting import frame_grid

    grid = frame_grid(train["vision"][:, 1:], rollout.vision, num_frames)[0].numpy()
    joints = codec.decode(rollout.motor).detach().numpy()  # (B, T, D) degrees
    fig, axes = plt.subplots(2, 1, figsize=(8, 3 + 1.6 * len(names)), gridspec_kw={"height_ratios": [len(names), 1.2]})
    axes[0].imshow(grid, cmap="gray", vmin=0, vmax=1)
    axes[0].set_yticks([(2 * i + 1) * grid.shape[0] / (2 * len(names)) for i in range(len(names))], names)
    axes[0].set_xticks([])
    axes[0].set_title("recorded (upper row) and generated in closed loop (lower row), frames 1-80", fontsize=9)
    target = train["joints"][:, 1:].numpy()
    for b, name in enumerate(names):
        for d in range(target.shape[-1]):
            (line,) = axes[1].plot(target[b, :, d], label=f"{name} joint {d} recorded")
            axes[1].plot(joints[b, :, d], "--", color=line.get_color(), label=f"{name} joint {d} generated")
    axes[1].set_xlabel("t")
    axes[1].set_ylabel("angle (deg)")
    axes[1].legend(fontsize=6, ncol=2)
    fig.tight_layout()
    return fig


def experiment1(run: Path, ckpt: str = "best", figure: Path | None = None) -> dict:
    path = find_checkpoint(ckpt, [run])
    model = PVMDNNModule.load_from_checkpoint(path, map_location="cpu")
    dm = datamodule_of(run / "config.yaml")
    train = dm.training_batch()
    scores, rollout = generation_scores(model.network, model.codec, train)
    if figure is not None:
        from pvmdnn.plotting import save_figure

        save_figure(generation_figure(train, rollout, model.codec, dm.sequence_info["names"]), figure, dpi=120)
    out = {"checkpoint": str(path), **scores, "vision_ratio": scores["vision_mse"] / scores["mean_frame_mse"]}
    for layer in ("VS", "PS"):
        states = model.network.initial_states[layer].detach()[: dm.num_sequences].flatten(1).double().numpy()
        out[f"silhouette_{layer}"] = initial_state_pca(states, dm.sequence_info["gesture"])["silhouette"]
    return out


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, required=True, help="a training's log folder (config.yaml, checkpoints/)")
    parser.add_argument("--ckpt", default="best", help="best, last or a checkpoint path (default: best)")
    parser.add_argument("--figure", type=Path, default=None, help="write recorded vs generated frames here (PNG)")
    args = parser.parse_args(argv)
    if not (args.run / "config.yaml").is_file():
        raise FileNotFoundError(f"--run {args.run}: no config.yaml (expected runs/<name>/version_<k>)")
    out = experiment1(args.run, args.ckpt, args.figure)
    print(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    run_script(main)

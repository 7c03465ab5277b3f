"""Figures and image grids for TensorBoard and for reports (matplotlib Agg, Pillow GIFs)."""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from pathlib import Path

import matplotlib

# Agg (files only) unless the user chose a backend: a notebook's inline one, MPLBACKEND, or pyplot imported first
if "ipykernel" not in sys.modules and "matplotlib.pyplot" not in sys.modules and "MPLBACKEND" not in os.environ:
    matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402


def frame_grid(target: torch.Tensor, predicted: torch.Tensor, num_frames: int = 8) -> torch.Tensor:
    """Rows of target / predicted frames for each sequence, as one image for ``add_image``.

    Args:
        target: (B, T, H, W) frames in [-1, 1].
        predicted: (B, T, H, W) frames in [-1, 1].
        num_frames: Evenly spaced time steps to show.

    Returns:
        (1, 2·B·(H+1), num_frames·(W+1)) grayscale image in [0, 1]: for each sequence a
        target row above a predicted row.
    """
    b, t, h, w = target.shape
    idx = torch.linspace(0, t - 1, min(num_frames, t)).round().long()
    rows = []
    for i in range(b):
        for x in (target[i], predicted[i]):
            frames = x[idx].detach().float().cpu()  # (n, H, W)
            frames = torch.nn.functional.pad(frames, (0, 1, 0, 1), value=1.0)  # white separators
            rows.append(torch.cat(list(frames), dim=1))  # (H+1, n(W+1))
    grid = torch.cat(rows, dim=0)
    return ((grid.clamp(-1, 1) + 1) / 2).unsqueeze(0)


def joint_figure(
    target_deg: np.ndarray | torch.Tensor,
    predicted_deg: np.ndarray | torch.Tensor,
    names: Sequence[str] | None = None,
    joint_names: Sequence[str] = ("left elbow", "right elbow"),
    max_panels: int = 8,
) -> Figure:
    """Target (solid) vs predicted (dashed) joint angles per sequence.

    Args:
        target_deg: (B, T, D) angles in degrees.
        predicted_deg: (B, T, D) angles in degrees.
        names: Optional sequence names for the panel titles.
        joint_names: Legend labels per joint.
        max_panels: At most this many sequences.
    """
    tgt = np.asarray(torch.as_tensor(target_deg).detach().cpu())
    prd = np.asarray(torch.as_tensor(predicted_deg).detach().cpu())
    n = min(len(tgt), max_panels)
    cols = min(4, n)
    rows = int(np.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.4 * rows), squeeze=False, sharey=True)
    for i in range(rows * cols):
        ax = axes.flat[i]
        if i >= n:
            ax.axis("off")
            continue
        for d in range(tgt.shape[-1]):
            label = joint_names[d] if d < len(joint_names) else f"joint {d}"
            (line,) = ax.plot(tgt[i, :, d], label=f"{label} target")
            ax.plot(prd[i, :, d], "--", color=line.get_color(), label=f"{label} predicted")
        ax.set_title(names[i] if names is not None else f"sequence {i}", fontsize=9)
        ax.set_xlabel("t")
    axes.flat[0].set_ylabel("angle (deg)")
    axes.flat[0].legend(fontsize=6)
    fig.tight_layout()
    return fig


def save_figure(fig: Figure, path: str | Path, **savefig_kwargs) -> Path:
    """Write ``fig`` to ``path`` and close it (pyplot keeps every open figure alive until closed)."""
    try:
        fig.savefig(path, **savefig_kwargs)
    finally:
        plt.close(fig)
    return Path(path)


def write_gif(path: str | Path, frames: np.ndarray | torch.Tensor, scale: int = 4, fps: float = 10.0) -> Path:
    """Write (T, H, W) frames in [-1, 1] as an animated grayscale GIF (Pillow)."""
    from PIL import Image

    x = np.asarray(torch.as_tensor(frames).detach().cpu(), dtype=np.float32)
    x = ((np.clip(x, -1, 1) + 1) * 127.5).astype(np.uint8)
    images = [Image.fromarray(f).resize((f.shape[1] * scale, f.shape[0] * scale), Image.NEAREST) for f in x]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    return path


def ers_figure(obs: dict, result, codec, error: np.ndarray, title: str, n_frames: int = 10):
    """Fig. 3 analogue: observed vs. predicted frames over time, joint trajectories, prediction error.

    Args:
        obs: Batch of one sequence: ``vision`` (1, L, H, W), ``joints`` (1, L, D).
        result: An :class:`~pvmdnn.ers.ERSResult` of that sequence (entry t predicts frame t+1).
        codec: Decodes the predicted softmax codes to degrees.
        error: Prediction error per step, (T',).
        title: Figure title.
        n_frames: Frames shown.
    """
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


def representation_pca_figure(
    train_acts: dict, test_acts: dict, train_names: list[str], labels: np.ndarray, title: str
):
    """Fig. 4 analogue: PCA of layer activations, training closed loop (solid) vs. ERS (dashed).

    Args:
        train_acts: layer -> (N, T, ...) closed-loop activations of the training primitives.
        test_acts: layer -> (1, T', ...) activations during ERS.
        train_names: Primitive names (legend).
        labels: True primitive label of each ERS step, (T',).
        title: Figure title.
    """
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


def log_target_vs_predicted(writer, stage: str, batch: dict, rollout, codec, step: int, n: int = 4) -> None:
    """The frame grid and joint figure of the first ``n`` sequences, targets against predictions, to TensorBoard.

    Args:
        writer: A ``SummaryWriter`` (``add_image``, ``add_figure``).
        stage: Tag prefix, e.g. ``"train"``.
        batch: ``vision`` (B, L, H, W) and ``joints`` (B, L, D) of the sequences.
        rollout: Their closed-loop predictions of frames 1..L-1 (:class:`~pvmdnn.states.Rollout`).
        codec: Decodes the predicted softmax codes to angles (:class:`~pvmdnn.codec.SoftmaxCodec`).
        step: The global step.
        n: Sequences shown.
    """
    target = batch["vision"][:n, 1:]  # (n, L-1, H, W)
    writer.add_image(f"{stage}/frames_target_vs_predicted", frame_grid(target, rollout.vision[:n]), step)
    fig = joint_figure(batch["joints"][:n, 1:], codec.decode(rollout.motor[:n]))
    writer.add_figure(f"{stage}/joints_target_vs_predicted", fig, step)

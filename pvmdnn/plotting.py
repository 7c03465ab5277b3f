"""Figures and image grids for TensorBoard and for reports (matplotlib Agg, Pillow GIFs)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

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

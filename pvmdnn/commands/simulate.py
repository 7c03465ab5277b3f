"""Simulate the MuJoCo primitives; write a contact sheet PNG and one GIF per primitive.

Usage::

    pvmdnn-simulate --config configs/demo.yaml [--data_dir data] [--length 80] [--out DIR]

The generator settings are the ``data.init_args`` of the YAML (a LightningCLI config
whose ``data`` is a :class:`~datamodules.primitives_datamodule.PrimitivesDataModule`),
overridden by ``--<arg> VALUE`` for any of that class's init args (values are parsed
as YAML, e.g. ``--primitives '[L-full-half, B-full-full]'`` or ``--codec_width null``).
The data are cached as the DataModule does (``data_dir/<cache key>/``); the pictures
go to ``--out`` (default: the cache folder): ``contact_sheet.png`` (frames of every
primitive with its joint angles), ``test_sheet.png`` (the ERS test sequences with
their labels) and ``gifs/<name>.gif``.
"""

from __future__ import annotations

import argparse
import inspect
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from datamodules.primitives_datamodule import PrimitivesDataModule
from datamodules.sequences import SequenceData, load_sequences
from datamodules.simulation.primitives import map_arms
from pvmdnn.cli import ArgumentParser, run_script


def _init_params() -> dict[str, inspect.Parameter]:
    params = inspect.signature(PrimitivesDataModule.__init__).parameters
    return {k: p for k, p in params.items() if k != "self"}


def data_args_from_yaml(path: str | Path) -> dict[str, Any]:
    """The ``data.init_args`` (or plain ``data`` mapping) of a LightningCLI YAML config.

    Raises:
        ValueError: If the file has no ``data`` section or names unknown arguments.
    """
    cfg = yaml.safe_load(Path(path).read_text()) or {}
    data = cfg.get("data")
    if data is None:
        raise ValueError(f"{path}: no 'data' section")
    if isinstance(data, dict) and "init_args" in data:
        data = data["init_args"] or {}
    if not isinstance(data, dict):
        raise ValueError(f"{path}: 'data' must be a mapping (class_path / init_args), got {data!r}")
    unknown = sorted(set(data) - set(_init_params()))
    if unknown:
        raise ValueError(
            f"{path}: data.init_args {unknown} are not PrimitivesDataModule arguments; valid: {sorted(_init_params())}"
        )
    return dict(data)


def parse_args(argv: list[str] | None = None) -> tuple[argparse.Namespace, dict[str, Any]]:
    """Parse the command line; returns the script options and the DataModule kwargs."""
    p = ArgumentParser(
        prog="pvmdnn-simulate",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--config", action="append", default=[], help="YAML config(s); later ones win")
    p.add_argument("--out", default=None, help="output folder for the pictures (default: the cache folder)")
    p.add_argument("--force", action="store_true", help="resimulate even when a valid cache exists")
    p.add_argument("--frames", type=int, default=10, help="frames per primitive on the contact sheet")
    p.add_argument("--gif_scale", type=int, default=4, help="GIF upscaling factor")
    p.add_argument("--no_gifs", action="store_true", help="skip the GIFs")
    group = p.add_argument_group("PrimitivesDataModule arguments (override the YAML)")
    for name, param in _init_params().items():
        group.add_argument(
            f"--{name}", type=yaml.safe_load, default=argparse.SUPPRESS, help=f"(default: {param.default!r})"
        )
    ns = p.parse_args(argv)
    kwargs: dict[str, Any] = {"isolate_renderer": False}  # this script never forks
    for path in ns.config:
        kwargs.update(data_args_from_yaml(path))
    kwargs.update({k: getattr(ns, k) for k in _init_params() if hasattr(ns, k)})
    return ns, kwargs


def contact_sheet(
    data: SequenceData, path: Path, frames: int = 10, control_dt: float = 0.05, mapping: str = "mirror"
) -> Path:
    """One row per primitive: ``frames`` evenly spaced frames and the joint-angle plot.

    The plot shows the learner's recorded elbows (solid) and the demonstrator's elbows
    mapped to the learner arm that imitates them (dotted).
    """
    from pvmdnn.plotting import plt, save_figure

    n, length = data.vision.shape[:2]
    steps = np.linspace(0, length - 1, frames).round().astype(int)
    demo = data.extra.get("demo_joints")
    if demo is not None:
        demo = map_arms(demo, mapping)
    fig = plt.figure(figsize=(frames * 0.9 + 3.6, n * 0.75 + 0.4), dpi=110)
    grid = fig.add_gridspec(n, frames + 4, wspace=0.05, hspace=0.25)
    names = data.names or [f"seq{i}" for i in range(n)]
    for i in range(n):
        for j, t in enumerate(steps):
            ax = fig.add_subplot(grid[i, j])
            ax.imshow(data.vision[i, t], cmap="gray", vmin=-1, vmax=1, interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if j == 0:
                ax.set_ylabel(names[i], rotation=0, ha="right", va="center", fontsize=7)
            if i == 0:
                ax.set_title(f"t={t}", fontsize=7)
        ax = fig.add_subplot(grid[i, frames:])
        t = np.arange(length)
        ax.plot(t, data.joints[i, :, 0], color="tab:blue", lw=1.2, label="learner left")
        ax.plot(t, data.joints[i, :, 1], color="tab:red", lw=1.2, label="learner right")
        if demo is not None:
            ax.plot(t, demo[i, :, 0], color="tab:blue", lw=0.7, ls=":", label="demo -> left")
            ax.plot(t, demo[i, :, 1], color="tab:red", lw=0.7, ls=":", label="demo -> right")
        ax.set_ylim(0, 120)
        ax.set_xlim(0, length - 1)
        ax.tick_params(labelsize=6, pad=1)
        ax.yaxis.tick_right()
        if i == 0:
            ax.legend(fontsize=5, ncol=2, loc="upper right", frameon=False)
        if i < n - 1:
            ax.set_xticklabels([])
        else:
            ax.set_xlabel(f"step ({control_dt * 1000:.0f} ms)", fontsize=7)
    return save_figure(fig, path, bbox_inches="tight")


def test_sheet(data: SequenceData, names: list[str], path: Path, frames: int = 16) -> Path:
    """ERS test sequences: frames, noisy and clean joints, and the per-step primitive labels."""
    from pvmdnn.plotting import plt, save_figure

    n, length = data.vision.shape[:2]
    steps = np.linspace(0, length - 1, frames).round().astype(int)
    clean = data.extra.get("joints_clean")
    fig = plt.figure(figsize=(frames * 0.7, n * 2.2), dpi=110)
    grid = fig.add_gridspec(2 * n, frames, hspace=0.35, wspace=0.05, height_ratios=[1, 1.6] * n)
    for i in range(n):
        for j, t in enumerate(steps):
            ax = fig.add_subplot(grid[2 * i, j])
            ax.imshow(data.vision[i, t], cmap="gray", vmin=-1, vmax=1, interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"{t}", fontsize=6, pad=1)
        ax = fig.add_subplot(grid[2 * i + 1, :])
        t = np.arange(length)
        labels = data.labels[i] if data.labels is not None else np.zeros(length, int)
        bounds = np.flatnonzero(np.diff(labels)) + 1
        for k, (a, b) in enumerate(zip(np.r_[0, bounds], np.r_[bounds, length])):
            ax.axvspan(a, b, color="0.92" if k % 2 else "0.85", lw=0)
            ax.text((a + b) / 2, 116, names[labels[a]], ha="center", va="top", fontsize=7)
        ax.plot(t, data.joints[i, :, 0], color="tab:blue", lw=0.8, label="left (noisy)")
        ax.plot(t, data.joints[i, :, 1], color="tab:red", lw=0.8, label="right (noisy)")
        if clean is not None:
            ax.plot(t, clean[i, :, 0], color="navy", lw=0.6, ls="--", label="left (clean)")
            ax.plot(t, clean[i, :, 1], color="darkred", lw=0.6, ls="--", label="right (clean)")
        ax.set_ylim(0, 120)
        ax.set_xlim(0, length - 1)
        ax.tick_params(labelsize=6)
        ax.legend(fontsize=5, ncol=4, loc="lower right", frameon=False)
    return save_figure(fig, path, bbox_inches="tight")


def write_gifs(data: SequenceData, folder: Path, scale: int = 4, control_dt: float = 0.05) -> list[Path]:
    """One looping GIF per sequence (grayscale, nearest-neighbour upscaled)."""
    from PIL import Image

    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    names = data.names or [f"seq{i}" for i in range(data.num_sequences)]
    for i, name in enumerate(names):
        u8 = np.clip((data.vision[i] + 1.0) * 127.5 + 0.5, 0, 255).astype(np.uint8)
        frames = [
            Image.fromarray(f, mode="L").resize((f.shape[1] * scale, f.shape[0] * scale), Image.NEAREST) for f in u8
        ]
        path = folder / f"{name}.gif"
        frames[0].save(path, save_all=True, append_images=frames[1:], duration=int(control_dt * 1000), loop=0)
        paths.append(path)
    return paths


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the script; returns the file paths and timings."""
    ns, kwargs = parse_args(argv)
    dm = PrimitivesDataModule(**kwargs)
    t0 = time.perf_counter()
    files = dm.simulate() if ns.force else dm.ensure_cache(validate=True)
    t_prepare = time.perf_counter() - t0
    t0 = time.perf_counter()
    train = load_sequences(files["train"])
    test = load_sequences(files["test"]) if "test" in files else None
    t_load = time.perf_counter() - t0
    what = "simulated" if dm.simulated else "cache valid, reused"
    print(f"{what}: {dm.cache_dir} ({t_prepare:.2f} s); loading took {t_load * 1000:.0f} ms")
    print(
        f"train: {train.num_sequences} x {train.length} frames {train.image_size}, joints "
        f"{train.joints.min():.1f}..{train.joints.max():.1f} deg"
    )
    out = Path(ns.out) if ns.out else dm.cache_dir
    out.mkdir(parents=True, exist_ok=True)
    dt = dm.config.control_dt
    result: dict[str, Any] = {
        "cache_dir": dm.cache_dir,
        "simulated": dm.simulated,
        "prepare_s": t_prepare,
        "load_s": t_load,
    }
    result["contact_sheet"] = contact_sheet(train, out / "contact_sheet.png", ns.frames, dt, dm.config.mapping)
    if test is not None:
        result["test_sheet"] = test_sheet(test, train.names or [], out / "test_sheet.png")
        print(f"test: {test.num_sequences} x {test.length} frames: {test.names}")
    if not ns.no_gifs:
        result["gifs"] = write_gifs(train, out / "gifs", ns.gif_scale, dt)
    print(f"pictures in {out}")
    return result


def run() -> None:
    """Console entry point ``pvmdnn-simulate``."""
    run_script(main)


if __name__ == "__main__":
    run()

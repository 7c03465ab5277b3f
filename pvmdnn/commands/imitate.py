"""Live imitation in MuJoCo: the learner robot executes what ERS infers from its eye camera.

    pvmdnn-imitate --config RUN/config.yaml --ckpt_path {CKPT,best,last} \
        [--order L-full-half B-half-full ... | --random 4] [--seed 0] [--time_jitter J] \
        [--conditions ers entrain scripted] [--budget_ms MS] [--window W --iterations N --lr LR] \
        [--device cpu|cuda] [--out DIR] [--tensorboard] [--no_pictures] [--no_progress]

The demonstrator performs a sequence of training primitives (``--order``, or ``--random N``
drawn with ``--seed``; never the order of a test sequence), each time-warped as the test
sequences are. Every control step the learner's eye camera renders the frame (the training
data's renderer and preprocessing), the condition consumes it and predicts the next step, and
the decoded predicted joint angles become the learner's elbow servo targets for the next
control period, reached (or not) through the physics. Conditions: ``ers`` (``OnlineERS`` on
vision with the model's ERS settings), ``entrain`` (visual entrainment, ``OnlineEntrainment``)
and ``scripted`` (the imitation controller of the training data, the reference).

Writes to ``--out`` (default ``imitation/<run>/``): ``scores.json`` (per run and per segment),
``trajectories.npz``, ``joints.png`` (executed vs reference elbows), ``<condition>.gif``
(learner's view | predicted frame | third-person stage view), and with ``--tensorboard`` the
same under ``tensorboard/``; prints a table.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported

import numpy as np  # noqa: E402
import torch  # noqa: E402
import yaml  # noqa: E402

from datamodules.primitives_datamodule import PrimitivesDataModule  # noqa: E402
from datamodules.simulation.primitives import (  # noqa: E402
    ImitationSimulator,
    PrimitiveConfig,
    map_arms,
    scripted_imitation,
    sequence_plan,
    test_segment_orders,
)
from datamodules.simulation.scene import STAGE_CAMERA, STAGE_SIZE, FrameRenderer  # noqa: E402
from pvmdnn.cli import ArgumentParser, find_checkpoint, run_script  # noqa: E402
from pvmdnn.codec import SoftmaxCodec  # noqa: E402
from pvmdnn.ers import ERSConfig, StateSubspace  # noqa: E402
from pvmdnn.evaluation import RecognitionTarget, ers_subspace, recognition_target  # noqa: E402
from pvmdnn.imitation import episode_scores, latency_stats, recognised_labels, segments_of  # noqa: E402
from pvmdnn.lightning_module import PVMDNNModule  # noqa: E402
from pvmdnn.network import PVMDNN, SLOW_LAYERS, context_activation  # noqa: E402
from pvmdnn.online_ers import OnlineEntrainment, OnlineERS  # noqa: E402
from pvmdnn.pretrained import expand_pretrained  # noqa: E402

CONDITION_NAMES = ("ers", "entrain", "scripted")
LABELS = {"ers": "ERS (vision)", "entrain": "visual entrainment", "scripted": "scripted (reference)"}


# ---------------------------------------------------------------------- setup
@dataclass
class Setup:
    """What every run of one checkpoint shares: the scene settings, the network and its references."""

    cfg: PrimitiveConfig
    model: PVMDNNModule
    ers_config: ERSConfig
    subspace: StateSubspace | None
    target: RecognitionTarget
    device: torch.device
    config_path: Path
    ckpt_path: Path

    @property
    def network(self) -> PVMDNN:
        return self.model.network

    @property
    def codec(self) -> SoftmaxCodec:
        return self.model.codec

    @property
    def names(self) -> list[str]:
        return self.cfg.names


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options shared by ``imitate.py`` and ``imitation_budget.py``."""
    p.add_argument("--config", required=True, help="the run's config.yaml (its data section sets the scene)")
    p.add_argument("--ckpt_path", required=True, help="a checkpoint, or best / last in the run's checkpoints folder")
    p.add_argument(
        "--pretrained", help="a shipped trained network by name (e.g. quick): instead of --config / --ckpt_path"
    )
    order = p.add_mutually_exclusive_group()
    order.add_argument("--order", nargs="+", metavar="PRIMITIVE", help="the primitives the demonstrator performs")
    order.add_argument("--random", type=int, metavar="N", help="N random training primitives (default 4)")
    p.add_argument("--seed", type=int, default=0, help="seed of --random and of the time warps")
    p.add_argument("--data_dir", default=None, help="the data cache root (default: the config's data_dir)")
    p.add_argument("--time_jitter", type=float, default=None, help="time-warp std (steps; default: the data's)")
    p.add_argument("--window", type=int, default=None, help="override the model's ERS window W")
    p.add_argument("--iterations", type=int, default=None, help="override the model's ERS iterations")
    p.add_argument("--lr", type=float, default=None, help="override the model's ERS learning rate")
    p.add_argument("--max_lag", type=int, default=10, help="largest lag (control steps) the lag search tries")
    p.add_argument("--device", default="cpu", help="torch device of the network (cpu, cuda, cuda:1, ...)")
    p.add_argument("--out", default=None, help="output folder (default imitation/<run>/)")
    p.add_argument("--no_progress", action="store_true", help="no progress bar")


def parse(argv: list[str] | None) -> argparse.Namespace:
    p = ArgumentParser(
        prog="pvmdnn-imitate",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_arguments(p)
    p.add_argument(
        "--conditions", nargs="+", default=list(CONDITION_NAMES), choices=CONDITION_NAMES, help="what to run"
    )
    p.add_argument(
        "--budget_ms", type=float, default=None, help="ERS time budget per control step, ms (default: the model's)"
    )
    p.add_argument("--tensorboard", action="store_true", help="also log to <out>/tensorboard")
    p.add_argument("--no_pictures", action="store_true", help="no GIFs, no stage view (only scores and the plot)")
    return p.parse_args(argv)


def resolve_checkpoint(ckpt: str, config: Path) -> Path:
    """A checkpoint path, or ``best`` / ``last`` in ``<run>/checkpoints/`` beside the run's config
    (:func:`pvmdnn.cli.find_checkpoint`)."""
    try:
        return find_checkpoint(ckpt, [config.parent])
    except FileNotFoundError as e:
        raise SystemExit(str(e)) from None


def scene_datamodule(config: Path, data_dir: str | None = None) -> PrimitivesDataModule:
    """The run's data module (simulates nothing yet): its settings are the scene's."""
    if not config.is_file():
        raise SystemExit(f"--config {config}: no such file")
    data = (yaml.safe_load(config.read_text()) or {}).get("data")
    if not isinstance(data, dict) or not str(data.get("class_path", "")).endswith("PrimitivesDataModule"):
        raise SystemExit(
            f"--config {config}: data.class_path must be datamodules.PrimitivesDataModule (the MuJoCo scene), "
            f"got {data.get('class_path') if isinstance(data, dict) else data!r}"
        )
    try:
        args = {**(data.get("init_args") or {}), "isolate_renderer": True}
        if data_dir is not None:
            args["data_dir"] = data_dir
        return PrimitivesDataModule(**args)
    except (TypeError, ValueError) as e:
        raise SystemExit(f"--config {config}: data.init_args: {e}") from e


def check_fits(hparams: dict[str, Any], cfg: PrimitiveConfig, ckpt: Path, config: Path) -> None:
    """One-line error unless the checkpoint's network takes the scene's frames and joints."""
    have = (tuple(hparams.get("image_size", ())), hparams.get("num_joints"), hparams.get("softmax_units"))
    want = ((cfg.image_height, cfg.image_width), 2, cfg.codec_units)
    if have != want:
        (h, w), d, s = have if len(have[0]) == 2 else (("?", "?"), have[1], have[2])
        raise SystemExit(
            f"{ckpt}: the checkpoint's network takes {h}x{w} frames and {d} joints x {s} softmax units, but the "
            f"scene of {config} renders {want[0][0]}x{want[0][1]} frames and has {want[1]} elbow joints x "
            f"{want[2]} units; pass the config of the run that made the checkpoint"
        )


def load_setup(opts: argparse.Namespace) -> Setup:
    """The scene settings, the trained network on ``--device``, the recognition reference and the ERS settings."""
    config = Path(opts.config)
    dm = scene_datamodule(config, opts.data_dir)
    ckpt = resolve_checkpoint(opts.ckpt_path, config)
    device = torch.device(opts.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit(f"--device {opts.device}: CUDA is not available on this machine")
    try:
        checkpoint = torch.load(ckpt, map_location="cpu", weights_only=False)
    except Exception as e:  # noqa: BLE001 (any unreadable file)
        raise SystemExit(f"--ckpt_path {ckpt}: not a readable checkpoint ({type(e).__name__}: {e})") from e
    check_fits(checkpoint.get("hyper_parameters", {}), dm.config, ckpt, config)
    model = PVMDNNModule.load_from_checkpoint(ckpt, map_location="cpu").eval().to(device)
    overrides = {k: getattr(opts, k) for k in ("window", "iterations", "lr") if getattr(opts, k) is not None}
    try:
        ers_config = model.ers_config.replace(**overrides)
    except ValueError as e:
        raise SystemExit(f"ERS settings: {e}") from e
    train = {k: v.to(device) for k, v in dm.training_batch().items()}  # simulates the data if not cached
    layers = model.recognition_layers
    layers = layers.get("vision", SLOW_LAYERS) if isinstance(layers, dict) else layers
    target = recognition_target(model.network, train, dm.sequence_info["gesture"], layers=tuple(layers))
    subspace = ers_subspace(model.network, train, ers_config)
    return Setup(dm.config, model, ers_config, subspace, target, device, config, ckpt)


def demonstration(setup: Setup, opts: argparse.Namespace) -> tuple[np.ndarray, np.ndarray]:
    """The demonstrator's plan (L, 2) and its per-step primitive labels (L,), never a test sequence's order."""
    names, cfg = setup.names, setup.cfg
    tests = {tuple(int(i) for i in row) for row in test_segment_orders(cfg)} if cfg.num_test_sequences else set()
    rng = np.random.default_rng(opts.seed)
    if opts.order:
        unknown = [n for n in opts.order if n not in names]
        if unknown:
            raise SystemExit(f"--order: {unknown} are not training primitives of this run; choose from {names}")
        segments = [names.index(n) for n in opts.order]
        if tuple(segments) in tests:
            raise SystemExit(f"--order {' '.join(opts.order)} is a test sequence's order; choose another")
    else:
        count = 4 if opts.random is None else opts.random
        if count < 1:
            raise SystemExit(f"--random {count}: need at least one primitive")
        for _ in range(1000):  # consecutive primitives differ; redraw a test sequence's order
            segments = [int(rng.integers(len(names)))]
            while len(segments) < count:
                nxt = int(rng.integers(len(names)))
                if nxt != segments[-1] or len(names) == 1:
                    segments.append(nxt)
            if tuple(segments) not in tests:
                break
        else:
            raise SystemExit(f"--random {count}: every order drawn is a test sequence's; give --order")
    plan, labels = sequence_plan(segments, cfg, rng, opts.time_jitter)
    return plan, labels


def demonstrated_order(labels: np.ndarray, names: list[str]) -> list[str]:
    """The names of the demonstrated primitives, in order."""
    return [names[int(labels[start])] for start, _ in segments_of(labels)]


# ---------------------------------------------------------------------- the live loop
@dataclass
class Episode:
    """What one run of the scene records (T control steps)."""

    condition: str
    executed: np.ndarray  # (T, 2) the learner's measured elbows (degrees)
    targets: np.ndarray  # (T-1, 2) its elbow servo targets from step k to k+1
    demo: np.ndarray  # (T, 2) the demonstrator's own elbows
    frames: np.ndarray  # (T, H, W) what the learner saw
    predicted: np.ndarray | None  # (T-1, H, W) the prediction at k of frame k+1
    activations: dict[str, torch.Tensor] | None  # layer -> (T-1, ...) v at steps 0..T-2
    stage: list[np.ndarray] = field(default_factory=list)  # (h, w, 3) third-person views
    render_ms: list[float] = field(default_factory=list)
    policy_ms: list[float] = field(default_factory=list)
    physics_ms: list[float] = field(default_factory=list)
    iterations: list[int] = field(default_factory=list)


def make_learner(setup: Setup, condition: str, budget_ms: float | None):
    """``OnlineERS`` on vision or ``OnlineEntrainment`` (vision external); ``None`` for the scripted run."""
    if condition == "ers":
        return OnlineERS(setup.network, setup.ers_config, "vision", subspace=setup.subspace, budget_ms=budget_ms)
    if condition == "entrain":
        return OnlineEntrainment(setup.network, "vision")
    return None


def run_condition(
    setup: Setup,
    sim: ImitationSimulator,
    plan: np.ndarray,
    condition: str,
    budget_ms: float | None = None,
    stage: FrameRenderer | None = None,
    progress: bool = True,
) -> Episode:
    """Run the scene once with the learner driven by ``condition``.

    Each control step k: render frame k (timed: render), the condition consumes it and its
    decoded prediction of the learner's joints at k+1 becomes the elbow servo targets (timed:
    policy), then ``mj_step`` runs one control period (timed: physics). The scripted reference
    holds the observed demonstrator elbows instead. The stage view is rendered outside the timed
    parts.
    """
    from tqdm.auto import tqdm

    cfg, codec, device = setup.cfg, setup.codec, setup.device
    steps = plan.shape[0]
    frame_shape = (cfg.image_height, cfg.image_width)
    ep = Episode(
        condition,
        executed=np.empty((steps, 2), np.float32),
        targets=np.empty((steps - 1, 2), np.float32),
        demo=np.empty((steps, 2), np.float32),
        frames=np.empty((steps, *frame_shape), np.float32),
        predicted=None if condition == "scripted" else np.empty((steps - 1, *frame_shape), np.float32),
        activations=None,
    )
    learner = make_learner(setup, condition, budget_ms)
    layers = setup.target.reference.layers
    acts: dict[str, list[torch.Tensor]] = {k: [] for k in layers}
    if learner is not None:
        learner.reset(1)
    sim.begin(plan, cfg)
    scene = sim.scene
    bar = tqdm(total=steps, desc=LABELS[condition], disable=not progress, leave=False, unit="step")
    for k in range(steps):
        t0 = time.perf_counter()
        frame = sim.observe()  # (H, W) in [-1, 1], as the training frames
        t1 = time.perf_counter()
        ep.frames[k] = frame
        ep.executed[k] = scene.angles("learner")
        ep.demo[k] = scene.angles("demo")
        if stage is not None:
            ep.stage.append(stage.render_rgb(scene.data))
        ep.render_ms.append((t1 - t0) * 1e3)
        if k == steps - 1:
            bar.update()
            break
        t2 = time.perf_counter()
        if learner is None:
            target = scripted_imitation(ep.demo[k], cfg)
        else:
            vision = torch.from_numpy(frame).to(device).unsqueeze(0)  # (1, H, W)
            own = torch.as_tensor(ep.executed[k], device=device)  # the learner's own joint reading, (D,)
            out = learner.step(vision=vision, motor=codec.encode(own).unsqueeze(0))  # motor (1, D, S)
            target = codec.decode(out.motor[0]).cpu().numpy()  # (D,) degrees: P^{k+1} decoded
            ep.predicted[k] = out.vision[0].detach().cpu().numpy()
            given = getattr(out, "activations", None) or {}
            for name in layers:
                v = given.get(name)
                v = context_activation(out.internal[name]) if v is None else v
                acts[name].append(v[0].detach().cpu())
            ep.iterations.append(int(out.iterations))
        t3 = time.perf_counter()
        sim.advance(k, target)  # the servos hold the target for one control period, through mj_step
        t4 = time.perf_counter()
        ep.targets[k] = target
        ep.policy_ms.append((t3 - t2) * 1e3)
        ep.physics_ms.append((t4 - t3) * 1e3)
        bar.set_postfix_str(f"{ep.policy_ms[-1]:.0f} ms", refresh=False)
        bar.update()
    bar.close()
    if learner is not None:
        ep.activations = {k: torch.stack(x) for k, x in acts.items()}  # (T-1, ...)
    return ep


def score(setup: Setup, ep: Episode, reference: Episode, labels: np.ndarray, max_lag: int) -> dict:
    """Scores of one run against the scripted reference (and of the reference against the demonstrator)."""
    recognised = None if ep.activations is None else recognised_labels(setup.target.reference, ep.activations)
    against = reference.executed if ep is not reference else map_arms(ep.demo, setup.cfg.mapping)
    out = episode_scores(
        ep.executed,
        against,
        labels,
        setup.names,
        ep.frames,
        ep.predicted,
        recognised,
        skip=setup.ers_config.window,
        max_lag=max_lag,
    )
    out["against"] = "demonstrator (mapped)" if ep is reference else "scripted imitation"
    control = np.add(np.add(ep.render_ms[:-1], ep.policy_ms), ep.physics_ms)  # (T-1,) one control step each
    out["latency_ms"] = {
        "render": latency_stats(ep.render_ms),
        "policy": latency_stats(ep.policy_ms),
        "physics": latency_stats(ep.physics_ms),
        "step": latency_stats(control),
    }
    out["real_time_factor"] = float(len(control) * setup.cfg.control_dt / (control.sum() / 1e3))
    out["iterations"] = (
        {"median": float(np.median(ep.iterations)), "min": min(ep.iterations), "max": max(ep.iterations)}
        if ep.iterations
        else None
    )
    return out


# ---------------------------------------------------------------------- outputs
def default_out(config: Path) -> Path:
    """``imitation/<logger name>/<version>/`` in the working directory, for ``runs/<name>/<version>/config.yaml``."""
    run = config.resolve().parent
    return Path("imitation") / run.parent.name / run.name


def check_out(out: Path) -> Path:
    docs = Path("docs").resolve()
    if out.resolve() == docs or docs in out.resolve().parents:
        raise SystemExit(f"--out {out}: imitation outputs never go into docs/; choose another folder")
    out.mkdir(parents=True, exist_ok=True)
    return out


def _fmt(x: Any, spec: str = ".2f") -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)


def format_table(results: dict[str, dict], control_dt: float) -> str:
    """One row per condition, then one per segment with the conditions side by side."""
    head = (
        f"{'condition':<22}{'joints RMSE °':>14}{'lag (steps)':>12}{'RMSE at lag °':>14}{'frame MSE':>11}"
        f"{'recognition':>12}{'step ms p50/p90/max':>22}{'RTF':>7}"
    )
    lines = [head, "-" * len(head)]
    for c, r in results.items():
        lat = r["latency_ms"]["step"]
        lines.append(
            f"{LABELS[c]:<22}{_fmt(r['joint_rmse_deg']):>14}{r['lag_steps']:>12d}{_fmt(r['lag_rmse_deg']):>14}"
            f"{_fmt(r['vision_mse'], '.4f'):>11}{_fmt(r['recognition_acc']):>12}"
            f"{_fmt(lat['median'], '.1f') + '/' + _fmt(lat['p90'], '.1f') + '/' + _fmt(lat['max'], '.1f'):>22}"
            f"{_fmt(r['real_time_factor']):>7}"
        )
    lines.append(f"(the scripted row is scored against the demonstrator; one control step = {control_dt * 1e3:g} ms)")
    networks = [c for c in results if c != "scripted"]
    if networks:
        group = 44
        lines += ["", " " * 18 + "".join(f"{LABELS[c]:-^{group}}  " for c in networks)]
        head = f"{'seg':<4}{'primitive':<14}" + "".join(
            f"{'RMSE °':>8}{'lag':>5}{'at lag °':>10}{'frame MSE':>10}{'recognised':>11}  " for _ in networks
        )
        lines += [head, "-" * len(head)]
        for j, seg in enumerate(results[networks[0]]["segments"]):
            row = f"{j:<4}{seg['primitive']:<14}"
            for c in networks:
                x = results[c]["segments"][j]
                row += f"{_fmt(x['joint_rmse_deg']):>8}{x['lag_steps']:>5d}{_fmt(x['lag_rmse_deg']):>10}"
                row += f"{_fmt(x['vision_mse'], '.4f'):>10} {x['recognised'] or '-':>10}  "
            lines.append(row.rstrip())
    lines += [
        "",
        f"{'latency (ms)':<22}" + "".join(f"{k + ' p50/p90/max':>26}" for k in ("render", "policy", "physics")),
    ]
    for c, r in results.items():
        cells = []
        for k in ("render", "policy", "physics"):
            x = r["latency_ms"][k]
            cells.append(f"{_fmt(x['median'], '.1f')}/{_fmt(x['p90'], '.1f')}/{_fmt(x['max'], '.1f')}")
        lines.append(f"{LABELS[c]:<22}" + "".join(f"{cell:>26}" for cell in cells))
    return "\n".join(lines)


def joint_plot(episodes: dict[str, Episode], labels: np.ndarray, names: list[str], cfg: PrimitiveConfig, path: Path):
    """Executed vs reference elbows (and the frame error) over time, segments marked (matplotlib PNG)."""
    from pvmdnn.plotting import plt

    control_dt = cfg.control_dt

    fig, axes = plt.subplots(3, 1, figsize=(13, 7.5), sharex=True, height_ratios=[1, 1, 0.7])
    steps = len(labels)
    t = np.arange(steps) * control_dt
    styles = {"scripted": dict(color="k", lw=1.6), "ers": dict(color="C0"), "entrain": dict(color="C1")}
    for d, joint in enumerate(("left elbow", "right elbow")):
        ax = axes[d]
        demo = map_arms(next(iter(episodes.values())).demo, cfg.mapping)  # the demonstrator, in the learner's arms
        ax.plot(t, demo[:, d], color="0.6", ls="--", lw=1.0, label="demonstrator (mapped)")
        for c, ep in episodes.items():
            ax.plot(t, ep.executed[:, d], label=f"{LABELS[c]} executed", **styles[c])
            if c != "scripted":
                ax.plot(t[1:], ep.targets[:, d], ls=":", lw=0.9, color=styles[c]["color"], label=f"{c} servo target")
        ax.set_ylabel(f"{joint} (deg)")
    for c, ep in episodes.items():
        if ep.predicted is not None:
            err = ((ep.predicted - ep.frames[1:]) ** 2).reshape(steps - 1, -1).mean(1)
            axes[2].plot(t[1:], err, color=styles[c]["color"], label=LABELS[c])
    axes[2].set_ylabel("frame MSE")
    axes[2].set_xlabel("time (s)")
    for start, _ in segments_of(labels):
        for ax in axes:
            ax.axvline(start * control_dt, color="0.7", lw=0.8)
        axes[0].text(start * control_dt, 1.02, names[int(labels[start])], transform=axes[0].get_xaxis_transform())
    axes[0].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    if axes[2].lines:
        axes[2].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    return fig


def _gray(frame: np.ndarray, height: int) -> np.ndarray:
    """(H, W) in [-1, 1] -> (height, W·height/H, 3) uint8, nearest-neighbour upscaled."""
    scale = max(1, height // frame.shape[0])
    img = ((np.clip(frame, -1, 1) + 1) * 127.5).astype(np.uint8)
    img = np.repeat(np.repeat(img, scale, 0), scale, 1)
    pad = height - img.shape[0]
    img = np.pad(img, ((pad // 2, pad - pad // 2), (0, 0)), constant_values=0)
    return np.repeat(img[..., None], 3, 2)


def gif_frames(ep: Episode, labels: np.ndarray, names: list[str], recognised: np.ndarray | None, dt: float):
    """Pillow images: learner's view | predicted frame | stage view, with a caption."""
    from PIL import Image, ImageDraw

    height = STAGE_SIZE[0]
    images = []
    blank = np.zeros_like(ep.frames[0])
    for k in range(len(ep.frames)):
        pred = ep.predicted[k - 1] if ep.predicted is not None and k > 0 else blank
        panels = [_gray(ep.frames[k], height), _gray(pred, height)]
        if ep.stage:
            panels.append(ep.stage[k])
        strip = np.concatenate(panels, 1)
        canvas = np.zeros((strip.shape[0] + 18, strip.shape[1], 3), np.uint8)
        canvas[18:] = strip
        img = Image.fromarray(canvas)
        draw = ImageDraw.Draw(img)
        rec = names[int(recognised[k - 1])] if recognised is not None and k > 0 else "-"
        draw.text(
            (4, 3),
            f"{LABELS[ep.condition]}   t={k * dt:5.2f} s   demonstrator: {names[int(labels[k])]}   recognised: {rec}",
            fill=(255, 255, 255),
        )
        w0 = panels[0].shape[1]
        for x, name in ((0, "learner's view"), (w0, "predicted frame"), (2 * w0, "stage")):
            if x < strip.shape[1]:
                draw.text((x + 4, 20), name, fill=(255, 220, 120))
        images.append(img)
    return images


def write_gif(images: list, path: Path, dt: float) -> Path:
    """An animated GIF at real-time speed (one frame per control step)."""
    images[0].save(path, save_all=True, append_images=images[1:], duration=max(20, int(round(dt * 1000))), loop=0)
    return path


def log_tensorboard(out: Path, results: dict, episodes: dict[str, Episode], fig, table: str, gifs: dict) -> None:
    """Scores, per-step traces, the joint plot, a few GIF frames and the table, under ``out/tensorboard``."""
    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(str(out / "tensorboard"))
    ref = episodes.get("scripted")
    for c, ep in episodes.items():
        for k in range(len(ep.executed)):
            writer.add_scalar(f"imitation/{c}/left_elbow_deg", float(ep.executed[k, 0]), k)
            writer.add_scalar(f"imitation/{c}/right_elbow_deg", float(ep.executed[k, 1]), k)
            if ref is not None and c != "scripted":
                err = float(np.sqrt(np.mean((ep.executed[k] - ref.executed[k]) ** 2)))
                writer.add_scalar(f"imitation/{c}/joint_error_deg", err, k)
        for k, ms in enumerate(ep.policy_ms):
            writer.add_scalar(f"imitation/{c}/policy_ms", ms, k)
        for key in ("joint_rmse_deg", "lag_rmse_deg", "vision_mse", "recognition_acc", "real_time_factor"):
            if results[c].get(key) is not None:
                writer.add_scalar(f"imitation/summary/{c}/{key}", results[c][key], 0)
    writer.add_figure("imitation/joints", fig, 0)
    for c, images in gifs.items():
        picks = np.linspace(0, len(images) - 1, min(8, len(images))).round().astype(int)
        for i, k in enumerate(picks):
            writer.add_image(f"imitation/{c}/frames", np.asarray(images[k].convert("RGB")), i, dataformats="HWC")
    writer.add_text("imitation/table", "```\n" + table + "\n```", 0)
    writer.close()


def run_all(
    setup: Setup,
    plan: np.ndarray,
    conditions: list[str],
    budget_ms: float | None,
    pictures: bool,
    progress: bool,
) -> dict[str, Episode]:
    """Run each condition (the scripted reference first) in the same scene, one after another."""
    sim = ImitationSimulator(setup.cfg, stage_camera=pictures)
    stage = FrameRenderer(sim.scene.model, *STAGE_SIZE, camera=STAGE_CAMERA) if pictures else None
    order = ["scripted"] + [c for c in conditions if c != "scripted"]
    try:
        return {c: run_condition(setup, sim, plan, c, budget_ms, stage, progress) for c in order}
    finally:
        if stage is not None:
            stage.close()
        sim.close()


def main(argv: list[str] | None = None) -> dict:
    opts = parse(expand_pretrained(list(argv or [])))
    if opts.budget_ms is not None and not opts.budget_ms > 0:
        raise SystemExit(f"--budget_ms must be > 0, got {opts.budget_ms}")
    setup = load_setup(opts)
    out = check_out(Path(opts.out) if opts.out else default_out(setup.config_path))
    plan, labels = demonstration(setup, opts)
    order = demonstrated_order(labels, setup.names)
    dt = setup.cfg.control_dt
    ers = setup.ers_config
    budget = opts.budget_ms if opts.budget_ms is not None else getattr(ers, "budget_ms", None)  # else the model's
    print(
        f"imitating {' -> '.join(order)}: {len(labels)} control steps of {dt * 1e3:g} ms; ERS W={ers.window}, "
        f"{ers.iterations} iterations, budget {budget or 'none'} ms, device {setup.device}",
        flush=True,
    )
    episodes = run_all(setup, plan, opts.conditions, opts.budget_ms, not opts.no_pictures, not opts.no_progress)
    reference = episodes["scripted"]
    results = {c: score(setup, ep, reference, labels, opts.max_lag) for c, ep in episodes.items()}
    shown = {c: results[c] for c in [*opts.conditions] if c in results}
    table = format_table(shown, dt)
    print(table)
    summary = {
        "config": str(setup.config_path),
        "checkpoint": str(setup.ckpt_path),
        "order": order,
        "seed": opts.seed,
        "time_jitter": setup.cfg.time_jitter if opts.time_jitter is None else opts.time_jitter,
        "control_dt": dt,
        "steps": len(labels),
        "device": str(setup.device),
        "budget_ms": budget,
        "ers": {k: getattr(setup.ers_config, k) for k in ("window", "iterations", "lr")},
        "conditions": shown,
    }
    (out / "scores.json").write_text(json.dumps(_plain(summary), indent=2) + "\n")
    np.savez_compressed(
        out / "trajectories.npz",
        labels=labels,
        plan=plan.astype(np.float32),
        **{f"{c}_executed": ep.executed for c, ep in episodes.items()},
        **{f"{c}_targets": ep.targets for c, ep in episodes.items()},
        **{f"{c}_predicted_frames": ep.predicted for c, ep in episodes.items() if ep.predicted is not None},
        frames=reference.frames,
        demo=reference.demo,
    )
    shown_eps = {c: episodes[c] for c in ["scripted", *opts.conditions] if c in episodes}
    fig = joint_plot(shown_eps, labels, setup.names, setup.cfg, out / "joints.png")
    gifs = {}
    if not opts.no_pictures:
        for c in opts.conditions:
            ep = episodes[c]
            rec = None if ep.activations is None else recognised_labels(setup.target.reference, ep.activations)
            gifs[c] = gif_frames(ep, labels, setup.names, rec, dt)
            write_gif(gifs[c], out / f"{c}.gif", dt)
    if opts.tensorboard:
        log_tensorboard(out, shown, shown_eps, fig, table, gifs)
    print(f"wrote {out}/scores.json, trajectories.npz, joints.png" + (", GIFs" if gifs else ""))
    return summary


def _plain(x: Any) -> Any:
    """JSON-ready: NumPy scalars to Python numbers, tuples to lists, NaN / inf to null."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, (np.integer, np.floating)):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def run() -> None:
    """Console entry point ``pvmdnn-imitate``."""
    run_script(main)


if __name__ == "__main__":
    run()

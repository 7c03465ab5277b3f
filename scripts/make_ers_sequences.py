"""ERS test sequences from a training file: its sequences concatenated, time-warped, with noisy joints.

``python scripts/make_ers_sequences.py --train train.npz --out ers/ --seeds 0 1 2 3``

writes ``ers/ers_seed<k>.npz`` for every seed, in the layout of :mod:`datamodules.sequences`, as the
paper's test sequences are made (Section IV.B: "four concatenated training patterns but with certain
fluctuation in the proprioceptive signal"): each test sequence joins ``--segments`` training sequences
(seeded permutations of them, as many as needed), each played under a smooth random time warp, and
adds N(0, ``--noise_std``²) degrees to every joint angle before encoding it with the training file's
codec (the file's ``codec`` array, ``--codec_width``, or the width fitted from its codes). The frames
are the recorded ones, linearly interpolated at the warped times. ``labels`` holds the training
sequence of every step, so ``trainer.test`` scores recognition.

Keep one seed for choosing settings (the validation draw, e.g. 0) and report on the others.

``--apart`` makes sequences in which the two joints move differently: joint 0 and the left half of the
frames follow one training sequence, joint 1 and the right half another (a different one where the
file has several, with its own warp). Such a sequence is outside what a file whose joints always move
together can teach; it has no ``labels`` (no single primitive per step).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from datamodules.sequence_datamodule import SequenceDataModule  # noqa: E402
from datamodules.sequences import SequenceData, load_sequences, save_sequences  # noqa: E402
from pvmdnn.codec import SoftmaxCodec  # noqa: E402


def time_warp(length: int, jitter: float, rng: np.random.Generator) -> np.ndarray:
    """A smooth, monotone random warp of the times 0..``length`` with fixed end points.

    tau(t) = t + z1 sin(π t / length) + z2 sin(2π t / length), z ~ N(0, jitter²), scaled down where
    needed so that |dtau/dt - 1| <= 0.5 (the warp of the project's simulated test sequences).

    Returns:
        (length + 1,) warped times in steps.
    """
    t = np.arange(length + 1, dtype=np.float64)
    z = rng.normal(0.0, jitter, size=2) if jitter > 0 else np.zeros(2)
    limit = 0.5 * length / np.pi
    size = abs(z[0]) + 2 * abs(z[1])
    if size > limit:
        z *= limit / size
    u = t / length
    return t + z[0] * np.sin(np.pi * u) + z[1] * np.sin(2 * np.pi * u)


def _at(x: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """x (L, ...) linearly interpolated at the fractional steps tau (M,) -> (M, ...)."""
    lo = np.clip(np.floor(tau).astype(int), 0, len(x) - 1)
    hi = np.clip(lo + 1, 0, len(x) - 1)
    f = (tau - lo).reshape(-1, *([1] * (x.ndim - 1)))
    return (1 - f) * x[lo] + f * x[hi]


def segment_order(num_train: int, num_sequences: int, segments: int, rng: np.random.Generator) -> np.ndarray:
    """(num_sequences, segments) training-sequence indices: seeded permutations, concatenated as needed."""
    need = num_sequences * segments
    order = np.concatenate([rng.permutation(num_train) for _ in range(-(-need // num_train))])
    return order[:need].reshape(num_sequences, segments).astype(np.int64)


def make_ers_sequences(
    data: SequenceData,
    codec: SoftmaxCodec,
    seed: int,
    num_sequences: int = 1,
    segments: int = 4,
    noise_std: float = 2.0,
    time_jitter: float = 2.0,
    apart: bool = False,
) -> dict[str, np.ndarray]:
    """ERS test sequences made from training sequences (see the module docstring).

    Args:
        data: The training file's sequences (N, L, ...); every one is taken to start at the home posture.
        codec: The codec of ``data.motor`` (decodes the recorded angles, encodes the noisy ones).
        seed: Seed of the segment order, the warps and the noise.
        num_sequences: Test sequences B.
        segments: Training sequences joined per test sequence.
        noise_std: Standard deviation of the joint noise (degrees).
        time_jitter: Size of the time warps (steps), see :func:`time_warp`.
        apart: Joint 0 / left half of the frames and joint 1 / right half from different sequences.

    Returns:
        ``vision`` (B, T, H, W), ``motor`` (B, T, D, S), ``joints`` (B, T, D) (noisy, what ``motor``
        encodes), ``joints_clean``, ``idxd``, ``segments`` (B, K), ``codec``, and ``labels`` (B, T)
        unless ``apart``; T = 1 + K (L - 1).
    """
    if segments < 1 or num_sequences < 1:
        raise ValueError(f"need segments >= 1 and num_sequences >= 1, got {segments}, {num_sequences}")
    if apart and data.num_joints < 2:
        raise ValueError(f"--apart needs 2 or more joints, the file has {data.num_joints}")
    rng_order, rng_warp, rng_noise = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(3))
    angles = data.joints if data.joints is not None else codec.decode(data.motor)  # (N, L, D)
    vision = data.vision.astype(np.float64)
    n, length = data.num_sequences, data.length
    order = segment_order(n, num_sequences, segments, rng_order)  # (B, K)
    partner = (order + (1 if n > 1 else 0)) % n  # the other half's sequence under ``apart``
    width = vision.shape[-1]
    out_v, out_j, labels = [], [], []
    for b in range(num_sequences):
        frames, joints, lab = [vision[order[b, 0], :1]], [angles[order[b, 0], :1]], [order[b, 0]]
        for k in range(segments):
            p = order[b, k]
            tau = time_warp(length - 1, time_jitter, rng_warp)[1:]  # (L-1,) warped times of frames 1..L-1
            v, j = _at(vision[p], tau), _at(angles[p], tau)
            if apart:
                q = partner[b, k]
                tau_q = time_warp(length - 1, time_jitter, rng_warp)[1:]
                v[..., width // 2 :] = _at(vision[q], tau_q)[..., width // 2 :]
                j[:, 1:] = _at(angles[q], tau_q)[:, 1:]
            frames.append(v)
            joints.append(j)
            lab += [p] * (length - 1)
        out_v.append(np.concatenate(frames))
        out_j.append(np.concatenate(joints))
        labels.append(lab)
    clean = np.stack(out_j)
    noisy = clean + rng_noise.normal(0.0, noise_std, size=clean.shape) if noise_std > 0 else clean
    noisy = np.clip(noisy, codec.low, codec.high)
    arrays = {
        "vision": np.clip(np.stack(out_v), -1, 1).astype(np.float32),
        "motor": codec.encode(noisy),
        "joints": noisy.astype(np.float32),
        "joints_clean": clean.astype(np.float32),
        "idxd": np.arange(num_sequences, dtype=np.int64),
        "segments": order,
    }
    if not apart:
        arrays["labels"] = np.asarray(labels, dtype=np.int64)
    return arrays


def main(argv: list[str] | None = None) -> list[Path]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--train", required=True, help="the training .npz")
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3], help="one file per seed")
    ap.add_argument("--num_sequences", type=int, default=1, help="test sequences per file")
    ap.add_argument("--segments", type=int, default=4, help="training sequences joined per test sequence")
    ap.add_argument("--noise_std", type=float, default=2.0, help="joint noise (degrees)")
    ap.add_argument("--time_jitter", type=float, default=2.0, help="time warp size (steps)")
    ap.add_argument("--apart", action="store_true", help="the two joints (and frame halves) follow different sequences")
    ap.add_argument("--codec_low", type=float, default=0.0)
    ap.add_argument("--codec_high", type=float, default=120.0)
    ap.add_argument("--codec_width", type=float, default=None, help="σ (degrees); default: the file's or fitted")
    opts = ap.parse_args(argv)
    dm = SequenceDataModule(
        opts.train, codec_low=opts.codec_low, codec_high=opts.codec_high, codec_width=opts.codec_width
    )
    data = load_sequences(opts.train)
    _ = dm.train_data  # resolves the codec (logged)
    out = Path(opts.out)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for seed in opts.seeds:
        arrays = make_ers_sequences(
            data, dm.codec, seed, opts.num_sequences, opts.segments, opts.noise_std, opts.time_jitter, opts.apart
        )
        arrays.pop("codec", None)
        name = f"ers_{'apart_' if opts.apart else ''}seed{seed}.npz"
        paths.append(save_sequences(out / name, codec=dm.codec, **arrays))
        print(
            f"{paths[-1]}: {arrays['vision'].shape[0]} sequences of {arrays['vision'].shape[1]} frames, "
            f"segments {arrays['segments'].tolist()}, codec {dm.codec}"
        )
    return paths


if __name__ == "__main__":
    main()

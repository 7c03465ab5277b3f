"""Where ERS on proprioception loses the frames: per segment, and per step since a primitive switch.

Runs ERS on proprioception and proprioceptive entrainment on the four ERS test sequences, with a run's
own ERS settings (plus any LightningCLI overrides), and prints the recalled frames' MSE of both, per
segment and, for the segments after the first, in bins of steps since the segment's first frame.
From the repository root, after ``make fit``::

    MUJOCO_GL=egl OMP_NUM_THREADS=1 .venv/bin/python benchmarks/probes/since_switch.py \
        runs/quick/version_0 best-epoch=645.ckpt [--model.init_args.ers.extensions.motor.proposals false]

(about 6 minutes alone on the 2-core machine). ``--npz FILE`` also saves the per-step errors.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path[:0] = [str(ROOT), str(ROOT / "scripts")]

from report import load_weights  # noqa: E402

from pvmdnn.cli import PVMDNNCLI  # noqa: E402
from pvmdnn.evaluation import ers_subspace, experiment2_scores, recognition_targets  # noqa: E402
from pvmdnn.recognition import segment_index  # noqa: E402

BINS = ((0, 10), (10, 20), (20, 30), (30, 40), (40, 60), (60, 1000))


def steps_since_start(seg: np.ndarray) -> np.ndarray:
    """(B, n) segment index per frame -> steps since that segment's first frame."""
    since = np.zeros_like(seg)
    for b in range(seg.shape[0]):
        count = 0
        for t in range(seg.shape[1]):
            if t > 0 and seg[b, t] != seg[b, t - 1]:
                count = 0
            since[b, t] = count
            count += 1
    return since


def main(argv: list[str]) -> None:
    npz = None
    if "--npz" in argv:
        i = argv.index("--npz")
        npz, argv = argv[i + 1], argv[:i] + argv[i + 2 :]
    run, ckpt, overrides = Path(argv[0]), argv[1], argv[2:]
    torch.set_num_threads(1)
    base = ["--config", str(run / "config.yaml"), "--test_after_fit", "false", "--trainer.logger", "false"]
    cli = PVMDNNCLI(args=[*base, *overrides])
    load_weights(cli.model, run / "checkpoints" / ckpt)
    model, dm = cli.model.eval(), cli.datamodule
    net, codec, info = model.network, model.codec, dm.sequence_info
    train = dm.training_batch()
    dm.setup("test")
    test = next(iter(dm.test_dataloader()))
    config = model.ers_config
    print(config)
    target = recognition_targets(net, train, info["gesture"], model.recognition_layers)
    start = time.perf_counter()
    with torch.inference_mode(False):
        scores, res = experiment2_scores(
            net, codec, test, config, target, ["ers_motor", "entrain_motor"], subspace=ers_subspace(net, train, config)
        )
    print(f"ERS and entrainment: {time.perf_counter() - start:.0f} s")
    for c, s in scores.items():
        print(c, {k: round(v, 5) for k, v in s.items()})
    ratio = scores["ers_motor"]["vision_mse"] / scores["entrain_motor"]["vision_mse"]
    print(f"frames over proprioceptive entrainment's: {ratio:.4f}")
    n = test["vision"].shape[1] - 1
    seg = segment_index(test["labels"])[:, 1 : n + 1].numpy()  # (B, n): segment of predicted frame t+1
    err = {
        c: (r.vision[:, :n] - test["vision"][:, 1 : n + 1]).pow(2).flatten(2).mean(-1).detach().numpy()
        for c, r in res.items()
    }
    e, b = err["ers_motor"], err["entrain_motor"]
    print("segment | ERS | entrainment | ratio")
    for k in range(int(seg.max()) + 1):
        m = seg == k
        print(f"{k + 1} | {e[m].mean():.4f} | {b[m].mean():.4f} | {e[m].mean() / b[m].mean():.3f}")
    since = steps_since_start(seg)
    print("segments 2-4, steps since the segment's first frame | ERS | entrainment | share of ERS's error")
    for lo, hi in BINS:
        m = (seg > 0) & (since >= lo) & (since < hi)
        label = f"{lo}-{hi}" if hi < n else f"{lo}+"
        print(f"{label} | {e[m].mean():.4f} | {b[m].mean():.4f} | {e[m].sum() / e.sum():.3f}")
    if npz:
        np.savez(npz, seg=seg, **{f"{c}_vision_error": x for c, x in err.items()})


if __name__ == "__main__":
    main(sys.argv[1:])

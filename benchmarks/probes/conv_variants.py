"""Two variants of the fast path's per-step convolutions, timed interleaved against what it runs now.

1. *One fused drive convolution.* The V_F and V_M drives are two stride-1 convolutions over buffers
   that both hold [w_F, w_M] (16 + 8 channels; 2 x 2 taps; outputs 16 and 8 channels, 22 x 30 and
   21 x 29). Their taps on w_M differ by one block, so one convolution computing both (24 outputs)
   needs w_M twice in its buffer (32 input channels, a third more arithmetic).
2. *Prepacked weights.* oneDNN's convolution with the weights reordered once
   (``torch.ops.mkldnn._reorder_convolution_weight``), as Inductor's freezing does, against
   ``F.conv2d``, which reorders them in every call, on the shapes of an ERS step at batch 8.

Usage: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/probes/conv_variants.py``. Prints medians in µs
of rounds that alternate the variants (A B A B ...).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from functools import partial

import torch
import torch.nn.functional as F


def interleaved(fns: dict[str, Callable[[], object]], rounds: int = 8, calls: int = 200) -> dict[str, float]:
    """Median µs a call of each function, over rounds that alternate their order."""
    for f in fns.values():
        for _ in range(20):
            f()
    times: dict[str, list[float]] = {k: [] for k in fns}
    for r in range(rounds):
        for k in list(fns)[:: 1 if r % 2 == 0 else -1]:
            t = time.perf_counter()
            for _ in range(calls):
                fns[k]()
            times[k].append((time.perf_counter() - t) / calls * 1e6)
    return {k: statistics.median(v) for k, v in times.items()}


def two_drives(zf, wf, bf, zm, wm, bm):
    """The fast path's V_F and V_M drive convolutions, as it runs them now."""
    return F.conv2d(zf, wf, bf), F.conv2d(zm, wm, bm)


def fused_drive() -> None:
    print("V_F + V_M drives: two convolutions against one with w_M twice (µs a step)")
    for batch in (1, 4, 8, 16):
        fmt = torch.channels_last if batch >= 4 else torch.contiguous_format  # as the fast path
        zf = torch.randn(batch, 24, 23, 31).contiguous(memory_format=fmt)
        zm = torch.randn(batch, 24, 22, 30).contiguous(memory_format=fmt)
        z = torch.randn(batch, 32, 23, 31).contiguous(memory_format=fmt)
        wf, wm, w = (
            torch.randn(*s).contiguous(memory_format=fmt) for s in ((16, 24, 2, 2), (8, 24, 2, 2), (24, 32, 2, 2))
        )
        bf, bm, b = torch.randn(16), torch.randn(8), torch.randn(24)
        t = interleaved({"two": partial(two_drives, zf, wf, bf, zm, wm, bm), "one": partial(F.conv2d, z, w, b)})
        print(f"  batch {batch:2d}: two {t['two']:6.0f}   one {t['one']:6.0f}   two / one {t['two'] / t['one']:.2f}")


def prepacked() -> None:
    print("oneDNN, batch 8, channels_last: F.conv2d against prepacked weights (µs a call)")
    shapes = [  # (input, weight, stride): the convolutions of an ERS step at batch 8
        ((8, 24, 23, 31), (16, 24, 2, 2), 1),
        ((8, 24, 22, 30), (8, 24, 2, 2), 1),
        ((8, 8, 21, 29), (12, 8, 5, 5), 2),
        ((8, 12, 10, 14), (12, 12, 2, 2), 1),
        ((8, 4, 24, 32), (16, 4, 3, 3), 1),
        ((8, 16, 24, 32), (4, 16, 3, 3), 1),
    ]
    for xs, ws, s in shapes:
        x = torch.randn(xs).contiguous(memory_format=torch.channels_last)
        w = torch.randn(ws).contiguous(memory_format=torch.channels_last)
        b = torch.randn(ws[0])
        packed = torch.ops.mkldnn._reorder_convolution_weight(w, [0, 0], [s, s], [1, 1], 1, list(xs))
        conv = partial(F.conv2d, x, w, b, stride=s)
        pre = partial(torch.ops.mkldnn._convolution_pointwise, x, packed, b, [0, 0], [s, s], [1, 1], 1, "none", [], "")
        assert torch.allclose(conv(), pre(), atol=1e-4)
        t = interleaved({"conv2d": conv, "prepacked": pre})
        ratio = t["conv2d"] / t["prepacked"]
        print(f"  {xs} * {ws}: conv2d {t['conv2d']:5.0f}   prepacked {t['prepacked']:5.0f}   ratio {ratio:.2f}")


if __name__ == "__main__":
    torch.set_num_threads(1)
    fused_drive()
    prepacked()

"""A hand-vectorised direct convolution against PyTorch's kernels on Table 1's per-step shapes.

Measures whether hand-written kernels could beat the per-op floor that keeps ``pvmdnn.fast`` at
2-3x the reference (README, section Speed). ``direct_conv.cpp`` is a stride-1 convolution over a
channels-last (NHWC) input, register-blocked over output pixels, with the output channels in
GCC vector registers (AVX2: 8 floats); it is compiled here with ``g++ -O3 -march=native`` and
called through ctypes on the same tensors as ``F.conv2d`` (NCHW, PyTorch's native kernel for small
batches, and channels_last, oneDNN). The three are timed interleaved, in rounds; medians are
printed. Run from the repository root::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/probes/direct_conv/direct_conv.py

Not used by the package: on these shapes it did not beat PyTorch (see README, section Speed).
"""

from __future__ import annotations

import ctypes
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import torch
import torch.nn.functional as F

HERE = Path(__file__).resolve().parent
# name: (output channels, input channels, taps, output rows, output cols): the stride-1 convs of
# pvmdnn.fast for Table 1 (blocked V_F = 16 channels on 22 x 30, V_M 8 on 21 x 29, V_S 12 on 9 x 13)
SHAPES = {
    "V_F drive (W_f)": (16, 24, 2, 22, 30),
    "V_M drive (W_m)": (8, 24, 2, 21, 29),
    "image into V_F (W_in)": (16, 4, 3, 22, 30),
    "V_F into the image (W_out)": (4, 16, 3, 24, 32),
    "V_S recurrent (W_s)": (12, 12, 2, 9, 13),
}


def build() -> ctypes.CDLL:
    out = Path(tempfile.mkdtemp()) / "libdirect_conv.so"
    cmd = ["g++", "-O3", "-march=native", "-fPIC", "-shared", str(HERE / "direct_conv.cpp"), "-o", str(out)]
    subprocess.run(cmd, check=True)
    lib = ctypes.CDLL(str(out))
    p, i = ctypes.c_void_p, ctypes.c_int
    lib.conv_s1_nhwc.argtypes = [p, p, p, p] + [i] * 7
    return lib


def per_call(f, n: int) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        f()
    return (time.perf_counter() - t0) / n * 1e6


def time_shape(lib: ctypes.CDLL, co: int, ci: int, m: int, ho: int, wo: int, b: int) -> dict[str, float]:
    """Median µs per call of F.conv2d (NCHW, channels_last) and the direct kernel, interleaved."""
    x = torch.randn(b, ci, ho + m - 1, wo + m - 1)
    w, bias = torch.randn(co, ci, m, m), torch.randn(co)
    xcl = x.contiguous(memory_format=torch.channels_last)
    xn, wp = x.permute(0, 2, 3, 1).contiguous(), w.permute(2, 3, 1, 0).contiguous()
    out = torch.empty(b, ho, wo, co)
    ptrs = (xn.data_ptr(), wp.data_ptr(), bias.data_ptr(), out.data_ptr())

    def direct() -> None:
        assert lib.conv_s1_nhwc(*ptrs, b, ho + m - 1, wo + m - 1, ci, co, m, m) == 0

    direct()
    err = (out.permute(0, 3, 1, 2) - F.conv2d(x, w, bias)).abs().max().item()
    assert err < 1e-3, f"the direct conv differs from F.conv2d by {err}"
    fns = {"nchw": lambda: F.conv2d(x, w, bias), "cl": lambda: F.conv2d(xcl, w, bias), "direct": direct}
    n = max(20, 4000 // b)
    for f in fns.values():  # warm-up
        per_call(f, n // 4)
    times: dict[str, list[float]] = {k: [] for k in fns}
    for r in range(7):  # rounds, the order rotated
        for k in list(fns)[r % 3 :] + list(fns)[: r % 3]:
            times[k].append(per_call(fns[k], n))
    return {k: statistics.median(v) for k, v in times.items()}


def main() -> None:
    torch.set_num_threads(1)
    lib = build()
    cap = torch.backends.cpu.get_cpu_capability()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread, CPU capability {cap}")
    print("| conv | batch | NCHW (µs) | channels_last (µs) | direct, NHWC (µs) | best / direct | GFLOP/s direct |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for name, (co, ci, m, ho, wo) in SHAPES.items():
        for b in (1, 4, 16):
            med = time_shape(lib, co, ci, m, ho, wo, b)
            flops = 2 * b * ho * wo * co * ci * m * m
            best = min(med["nchw"], med["cl"])
            print(
                f"| {name} | {b} | {med['nchw']:.0f} | {med['cl']:.0f} | {med['direct']:.0f} | "
                f"{best / med['direct']:.2f} | {flops / med['direct'] / 1e3:.1f} |"
            )


if __name__ == "__main__":
    main()

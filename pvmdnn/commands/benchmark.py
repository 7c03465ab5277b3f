"""Benchmark the fast rollout (pvmdnn.fast) against the plain reference, side by side.

Both implementations run in one process, on the same weights and data, interleaved
(reference, fast, reference, fast, ... with alternating order), after a warm-up; the
reported numbers are medians over ``--repeats`` and the ratios reference / fast.

Workloads (Table 1 network unless ``--tiny``):

* ``train_epoch``: one training epoch of 16 sequences x 80 steps: closed-loop rollout,
  E_V + E_P, BPTT through all steps, one Adam step on all parameters (with the learned
  initial states).
* ``ers_step_b1`` / ``ers_step_b8``: one ERS time step at t >= W (W=30, 50 iterations)
  for batch 1 and 8: weights frozen, Adam (lr 0.1) on the window's initial states only.
  Uses :class:`pvmdnn.ers.ErrorRegression` (``optimise_window`` + the window's continuation)
  when it is available, else 50 iterations of rollout / loss / backward / Adam.
* ``generate``: closed-loop generation of 16 x 80 steps without gradients.

Also reports the arithmetic each workload needs (FLOPs of the reference's ops, counted once with
``torch.utils.flop_counter``: the fast path computes the same terms plus some zero taps), the
resulting GFLOP/s of both implementations, and the GFLOP/s of one large matmul on the same
threads: how far the tiny convolutions of Table 1 are from what this CPU does on friendly shapes.

Also reports the peak RSS of a Table-1 training epoch of each implementation, measured in a
fresh child process (its VmHWM, else ``resource.getrusage(...).ru_maxrss``), and writes
everything as JSON.

Usage::

    pvmdnn-benchmark [--threads 1] [--device cpu|cuda] [--repeats 5]
        [--quick] [--tiny] [--compile] [--out benchmarks/results.json]

``--compile`` adds a third implementation, the reference with its time step under
``torch.compile`` (Inductor), timed against the reference for training, ERS at batch 1 and
generation: what compiling the plain code buys, next to the hand-written fast path.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

from pvmdnn.cli import ArgumentParser, UsageError, run_script
from pvmdnn.config import ProprioceptivePathwayConfig, VisualPathwayConfig
from pvmdnn.memory import keep_freed_memory
from pvmdnn.network import LAYERS, PVMDNN, prediction_errors

IMPLS = ("reference", "fast")
TINY = dict(
    image_size=(12, 16),
    visual=VisualPathwayConfig(channels=(2, 3, 4), kernels=(3, 4, 3)),
    proprio=ProprioceptivePathwayConfig(units=(5, 4, 3)),
)


def build_network(tiny: bool, device: torch.device, impl: str = "reference", seed: int = 0) -> PVMDNN:
    torch.manual_seed(seed)
    net = PVMDNN(**TINY, impl=impl) if tiny else PVMDNN(impl=impl)
    with torch.no_grad():  # non-zero biases and initial states, as after some training
        for name, p in net.named_parameters():
            if name.startswith("initial_states") or ".b_" in name:
                p.normal_(0, 0.3)
    return net.to(device)


def make_data(net: PVMDNN, batch: int, steps: int, device: torch.device, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    h, w = net.image_size
    vision = torch.rand(batch, steps + 1, h, w, generator=g) * 2 - 1
    motor = torch.softmax(torch.randn(batch, steps + 1, net.num_joints, net.softmax_units, generator=g), -1)
    return vision.to(device), motor.to(device)


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


# ---------------------------------------------------------------------------- workloads
class TrainEpoch:
    """One epoch over all sequences (one batch), Table 1: forward, backward, Adam step."""

    def __init__(self, net: PVMDNN, vision, motor, steps: int) -> None:
        self.net, self.vision, self.motor, self.steps = net, vision, motor, steps
        self.index = torch.arange(vision.shape[0], device=vision.device) % net.num_sequences
        self.opt = torch.optim.Adam(net.parameters(), lr=1e-3)

    def __call__(self) -> None:
        net, T = self.net, self.steps
        self.opt.zero_grad(set_to_none=True)
        r = net.rollout(net.learned_initial_internal(self.index), T, "closed", self.vision, self.motor)
        e_v, e_p = prediction_errors(r, self.vision[:, 1 : T + 1], self.motor[:, 1 : T + 1])
        (e_v + e_p).mean().backward()
        self.opt.step()


class ERSStep:
    """One ERS time step at t >= W: ``iterations`` Adam updates of U_{t-W}, weights frozen."""

    def __init__(self, net: PVMDNN, vision, motor, window: int, iterations: int) -> None:
        self.net, self.window, self.iterations = net, window, iterations
        batch = vision.shape[0]
        self.v_in, self.m_in = vision[:, :1], motor[:, :1]
        self.target_v, self.target_m = vision[:, 1 : window + 1], motor[:, 1 : window + 1]
        self.params = {
            k: (0.1 * torch.randn(batch, *net.layer_shape(k), generator=torch.Generator().manual_seed(2)))
            .to(vision.device)
            .requires_grad_(True)
            for k in LAYERS
        }
        self.uses_ers = False
        try:
            from pvmdnn.ers import ErrorRegression, ERSConfig

            self.ers = ErrorRegression(net, ERSConfig(window=window, iterations=iterations))
            self.w = self.ers.modality_weights("both", batch, vision)
            self.uses_ers = hasattr(self.ers, "optimise_window")
        except ImportError:  # pragma: no cover - depends on the checkout
            self.ers = None

    def __call__(self) -> None:
        net = self.net
        frozen = [(p, p.requires_grad) for p in net.weights()]
        for p, _ in frozen:
            p.requires_grad_(False)
        try:
            opt = torch.optim.Adam(list(self.params.values()), lr=0.1)
            if self.uses_ers:  # the ERS time step as ErrorRegression runs it (window start s=1)
                step = self.window + 1
                self.ers.optimise_window(
                    self.params, opt, 1, self.v_in, self.m_in, self.target_v, self.target_m, self.w, step
                )
                with torch.no_grad():
                    net.rollout(
                        self.ers._window_state(self.params, 1),
                        self.window + 1,
                        "closed",
                        self.v_in,
                        self.m_in,
                        record="all",
                    )
            else:
                for _ in range(self.iterations):
                    opt.zero_grad(set_to_none=True)
                    r = net.rollout(self.params, self.window, "closed", self.v_in, self.m_in)
                    e_v, e_p = prediction_errors(r, self.target_v, self.target_m)
                    (e_v + e_p).sum().backward()
                    opt.step()
        finally:
            for p, flag in frozen:
                p.requires_grad_(flag)


class Generate:
    """Closed-loop generation without gradients."""

    def __init__(self, net: PVMDNN, vision, motor, steps: int) -> None:
        self.net, self.vision, self.motor, self.steps = net, vision, motor, steps
        self.index = torch.arange(vision.shape[0], device=vision.device) % net.num_sequences

    def __call__(self) -> None:
        with torch.no_grad():
            self.net.rollout(
                self.net.learned_initial_internal(self.index), self.steps, "closed", self.vision, self.motor
            )


def time_pair(make, repeats: int, warmup: int, device: torch.device, impls: tuple[str, str] = IMPLS) -> dict:
    """Median wall seconds of make(impl)() for two implementations, interleaved; ratio first / second.

    Also the median process CPU seconds (user + system, all threads) of the same runs: on a shared
    machine a single-threaded run's CPU time does not count the time it waited for a core.
    """
    runs = {impl: make(impl) for impl in impls}
    times: dict[str, list[float]] = {impl: [] for impl in impls}
    cpu: dict[str, list[float]] = {impl: [] for impl in impls}
    for i in range(warmup + repeats):
        order = impls if i % 2 == 0 else impls[::-1]
        for impl in order:
            sync(device)
            t0, c0 = time.perf_counter(), time.process_time()
            runs[impl]()
            sync(device)
            if i >= warmup:
                times[impl].append(time.perf_counter() - t0)
                cpu[impl].append(time.process_time() - c0)
    a, b = impls
    med = {impl: statistics.median(times[impl]) for impl in impls}
    med_cpu = {impl: statistics.median(cpu[impl]) for impl in impls}
    return {
        f"{a}_s": med[a],
        f"{b}_s": med[b],
        "ratio": med[a] / med[b],
        f"{a}_cpu_s": med_cpu[a],
        f"{b}_cpu_s": med_cpu[b],
        "cpu_ratio": med_cpu[a] / med_cpu[b],
        f"{a}_runs_s": times[a],
        f"{b}_runs_s": times[b],
    }


def compiled_reference(base: PVMDNN) -> PVMDNN:
    """A copy of the reference network whose time step (Eq. (1)-(4)) runs under ``torch.compile``.

    The rollout loop stays in Python; each step is one compiled graph (Inductor fuses the
    elementwise terms, the convolutions stay library calls). Shapes are static, so each workload
    compiles once, in its warm-up call.
    """
    net = copy.deepcopy(base)
    net.impl = "reference"
    net.step = torch.compile(net.step, dynamic=False)
    return net


def time_compiled(nets: dict, vision, motor, steps, window, iterations, repeats, warmup, device) -> dict:
    """Reference against the compiled reference (``--compile``), and the compile time of each workload."""
    out: dict = {"closed_loop_max_abs_diff": check_same(nets["reference"], nets["compiled"], vision, motor, steps)}
    work = {
        "train_epoch": lambda n: TrainEpoch(n, vision, motor, steps),
        "ers_step_b1": lambda n: ERSStep(n, vision[:1], motor[:1], window, iterations),
        "generate": lambda n: Generate(n, vision, motor, steps),
    }
    for key, make in work.items():
        run = make(nets["compiled"])
        sync(device)
        t0 = time.perf_counter()
        run()  # compiles
        sync(device)
        first = time.perf_counter() - t0
        r = time_pair(lambda impl, make=make: make(nets[impl]), repeats, warmup, device, ("reference", "compiled"))
        r["first_call_s"] = first
        out[key] = r
        print(f"  {key} compiled: {r['ratio']:.2f}x the reference (first call {first:.1f} s)", flush=True)
    return out


# ---------------------------------------------------------------------------- arithmetic
def count_flops(run) -> int:
    """FLOPs of the aten ops (forward and backward) of one call of ``run``."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        run()
    return int(counter.get_total_flops())


def workload_flops(net: PVMDNN, vision, motor, steps: int, window: int, iterations: int) -> dict[str, int]:
    """FLOPs of every workload on the reference implementation (ERS from 1- and 2-iteration counts)."""
    flops = {
        "train_epoch": count_flops(TrainEpoch(net, vision, motor, steps)),
        "generate": count_flops(Generate(net, vision, motor, steps)),
    }
    for b in (1, 8):
        one, two = (count_flops(ERSStep(net, vision[:b], motor[:b], window, k)) for k in (1, 2))
        flops[f"ers_step_b{b}"] = one + (iterations - 1) * (two - one)
    return flops


def matmul_gflops(device: torch.device, n: int = 1024, repeats: int = 10) -> float:
    """GFLOP/s of an n x n float32 matmul: what the CPU (or GPU) does on friendly shapes."""
    a, b = torch.randn(n, n, device=device), torch.randn(n, n, device=device)
    for _ in range(3):
        a @ b
    sync(device)
    t0 = time.perf_counter()
    for _ in range(repeats):
        a @ b
    sync(device)
    return 2 * n**3 * repeats / (time.perf_counter() - t0) / 1e9


# ---------------------------------------------------------------------------- peak RSS
def rss_child(impl: str, tiny: bool, threads: int) -> None:
    """Entry of the child process: one training epoch, then print the peak RSS in KiB (allocator set in main)."""
    torch.set_num_threads(threads)
    device = torch.device("cpu")
    net = build_network(tiny, device, impl)
    vision, motor = make_data(net, 16, 80 if not tiny else 10, device)
    TrainEpoch(net, vision, motor, vision.shape[1] - 1)()
    print(json.dumps({"peak_rss_kib": _peak_rss_kib()}))


def _peak_rss_kib() -> tuple[int, str]:
    """This process's peak RSS in KiB. After fork+exec, Linux's ru_maxrss keeps the parent's
    high-water mark, so the per-process VmHWM of /proc/self/status is preferred."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]), "VmHWM"
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, "ru_maxrss"


def peak_rss(impl: str, tiny: bool, threads: int) -> float | None:
    cmd = [sys.executable, "-m", "pvmdnn.commands.benchmark", "--rss-child", impl, "--threads", str(threads)]
    if tiny:
        cmd.append("--tiny")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))  # the child imports what we import
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, check=True, env=env, timeout=600).stdout
        return json.loads(out.strip().splitlines()[-1])["peak_rss_kib"][0] / 1024.0  # MiB
    except (subprocess.SubprocessError, ValueError, KeyError, IndexError) as exc:
        print(f"peak RSS measurement of {impl} failed: {exc}", file=sys.stderr)
        return None


def peak_cuda_memory(nets: dict, vision, motor, steps: int) -> dict[str, float]:
    """Peak CUDA memory (MiB, ``torch.cuda.max_memory_allocated``) of one training epoch of each implementation."""
    out = {}
    for impl in IMPLS:
        run = TrainEpoch(nets[impl], vision, motor, steps)
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        run()
        torch.cuda.synchronize()
        out[impl] = torch.cuda.max_memory_allocated() / 2**20
    return out


def cuda_info(device: torch.device) -> dict:
    """What the JSON should say about the GPU (nothing on CPU)."""
    if device.type != "cuda":
        return {}
    return {
        "gpu": torch.cuda.get_device_name(device),
        "cuda": torch.version.cuda,
        "cudnn": torch.backends.cudnn.version(),
        "cudnn_allow_tf32": torch.backends.cudnn.allow_tf32,  # convolutions in TF32 (PyTorch's default)
        "matmul_allow_tf32": torch.backends.cuda.matmul.allow_tf32,
    }


# ---------------------------------------------------------------------------- main
def check_same(net_ref: PVMDNN, net_fast: PVMDNN, vision, motor, steps: int) -> float:
    """Max abs difference of the closed-loop predictions of the two implementations."""
    with torch.no_grad():
        idx = torch.arange(vision.shape[0], device=vision.device) % net_ref.num_sequences
        a = net_ref.rollout(net_ref.learned_initial_internal(idx), steps, "closed", vision, motor)
        b = net_fast.rollout(net_fast.learned_initial_internal(idx), steps, "closed", vision, motor)
        return max((a.vision - b.vision).abs().max().item(), (a.motor_log - b.motor_log).abs().max().item())


def main(argv: list[str] | None = None) -> dict:
    ap = ArgumentParser(
        prog="pvmdnn-benchmark", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--threads", type=int, default=1, help="torch.set_num_threads (default 1)")
    ap.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    ap.add_argument("--repeats", type=int, default=None, help="timed repeats per workload (default 5, --quick 1)")
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--quick", action="store_true", help="fewer repeats and ERS iterations (smoke test)")
    ap.add_argument("--tiny", action="store_true", help="tiny network and sizes (for tests)")
    ap.add_argument("--no-rss", action="store_true", help="skip the peak-RSS child processes")
    ap.add_argument("--out", default="benchmarks/results.json")
    ap.add_argument(
        "--compile", action="store_true", help="also time the reference with torch.compile on its time step"
    )
    ap.add_argument(
        "--allocator",
        choices=("keep", "default"),
        default="keep",
        help="keep: pvmdnn.memory.keep_freed_memory() for both implementations (what training uses); "
        "default: glibc's own settings (to measure what that buys)",
    )
    ap.add_argument("--rss-child", choices=IMPLS, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.allocator == "default":
        os.environ["PVMDNN_KEEP_FREED_MEMORY"] = "0"  # also for the peak-RSS children
    allocator_tuned = keep_freed_memory()
    if args.rss_child:
        rss_child(args.rss_child, args.tiny, args.threads)
        return {}
    if args.device == "cuda" and not torch.cuda.is_available():
        raise UsageError(
            f"--device cuda: no CUDA device is visible to torch {torch.__version__} (built for CUDA "
            f"{torch.version.cuda}); run on a machine with an NVIDIA GPU and a CUDA build of torch, or use --device cpu"
        )
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    repeats = args.repeats if args.repeats is not None else (1 if args.quick else 5)
    ers_repeats = max(1, repeats // 2) if not args.quick else 1
    tiny = args.tiny
    batch, steps = 16, (10 if tiny else 80)
    window, iterations = (5, 3) if tiny else (30, 5 if args.quick else 50)

    base = build_network(tiny, device)
    nets = {"reference": base, "fast": copy.deepcopy(base)}
    nets["fast"].impl = "fast"
    vision, motor = make_data(base, batch, max(steps, window), device)
    max_diff = check_same(nets["reference"], nets["fast"], vision, motor, steps)

    results: dict[str, dict] = {}
    print(
        f"threads={args.threads} device={device} repeats={repeats} (ERS {ers_repeats}) "
        f"{'tiny' if tiny else 'Table 1'} network; closed-loop max |ref - fast| = {max_diff:.2e}",
        flush=True,
    )
    results["train_epoch"] = time_pair(
        lambda impl: TrainEpoch(nets[impl], vision, motor, steps), repeats, args.warmup, device
    )
    print(f"  train_epoch done: {results['train_epoch']['ratio']:.2f}x", flush=True)
    for b in (1, 8):
        results[f"ers_step_b{b}"] = time_pair(
            lambda impl, b=b: ERSStep(nets[impl], vision[:b], motor[:b], window, iterations),
            ers_repeats,
            args.warmup,
            device,
        )
        print(f"  ers_step_b{b} done: {results[f'ers_step_b{b}']['ratio']:.2f}x", flush=True)
    results["generate"] = time_pair(
        lambda impl: Generate(nets[impl], vision, motor, steps), repeats, args.warmup, device
    )
    scaling = {impl: results["ers_step_b8"][f"{impl}_s"] / results["ers_step_b1"][f"{impl}_s"] for impl in IMPLS}
    flops = workload_flops(nets["reference"], vision, motor, steps, window, iterations)
    for key, n in flops.items():
        r = results[key]
        r["gflop"] = n / 1e9
        r["reference_gflops"], r["fast_gflops"] = n / r["reference_s"] / 1e9, n / r["fast_s"] / 1e9
    gemm = matmul_gflops(device)
    compiled = None
    if args.compile:
        nets["compiled"] = compiled_reference(base)
        compiled = time_compiled(nets, vision, motor, steps, window, iterations, repeats, args.warmup, device)

    rss = {
        impl: (None if args.no_rss or device.type != "cpu" else peak_rss(impl, tiny, args.threads)) for impl in IMPLS
    }
    gpu_memory = peak_cuda_memory(nets, vision, motor, steps) if device.type == "cuda" else None
    uses_ers = ERSStep(nets["fast"], vision[:1], motor[:1], window, iterations).uses_ers
    report = {
        "config": {
            "network": "tiny" if tiny else "table1",
            "batch": batch,
            "steps": steps,
            "ers_window": window,
            "ers_iterations": iterations,
            "ers_uses_error_regression": uses_ers,
            "threads": args.threads,
            "device": str(device),
            "repeats": repeats,
            "ers_repeats": ers_repeats,
            "warmup": args.warmup,
            "quick": args.quick,
            "torch": torch.__version__,
            "python": platform.python_version(),
            "machine": platform.machine(),
            "cpu_count": os.cpu_count(),
            "torch_compile": "reference step compiled (compiled_reference)" if args.compile else "not used",
            "allocator": "keep_freed_memory" if allocator_tuned else "default",
            **cuda_info(device),
        },
        "closed_loop_max_abs_diff": max_diff,
        "results": results,
        "ers_b8_over_b1": scaling,
        "matmul_1024_gflops": gemm,
        "peak_rss_mib": rss,
    }
    if gpu_memory is not None:
        report["peak_cuda_memory_mib"] = gpu_memory
    if compiled is not None:
        report["compiled_reference"] = compiled
    rows = [
        ("train_epoch", f"training epoch {batch}x{steps} (fwd+bwd+Adam)"),
        ("ers_step_b1", f"ERS time step, batch 1 (W={window}, {iterations} it)"),
        ("ers_step_b8", f"ERS time step, batch 8 (W={window}, {iterations} it)"),
        ("generate", f"closed-loop generation {batch}x{steps}, no grad"),
    ]
    print(
        f"\n{'workload':44s} {'reference':>12s} {'fast':>12s} {'ratio':>8s} {'CPU-time ratio':>15s} "
        f"{'GFLOP':>7s} {'GFLOP/s ref':>12s} {'fast':>6s}"
    )
    for key, label in rows:
        r = results[key]
        print(
            f"{label:44s} {r['reference_s'] * 1e3:10.1f}ms {r['fast_s'] * 1e3:10.1f}ms {r['ratio']:7.2f}x "
            f"{r['cpu_ratio']:14.2f}x {r['gflop']:7.2f} {r['reference_gflops']:12.1f} {r['fast_gflops']:6.1f}"
        )
    print(f"{'1024 x 1024 matmul, same threads (GFLOP/s)':44s} {gemm:11.1f}")
    print(f"{'ERS batch 8 / batch 1':44s} {scaling['reference']:11.2f}x {scaling['fast']:11.2f}x")
    if any(v is not None for v in rss.values()):
        print(
            f"{'peak RSS of a training epoch (MiB)':44s} "
            + " ".join(f"{v:11.0f} " if v is not None else f"{'n/a':>11s} " for v in (rss["reference"], rss["fast"]))
        )
    if gpu_memory is not None:
        print(
            f"{'peak CUDA memory of a training epoch (MiB)':44s} "
            f"{gpu_memory['reference']:11.0f}  {gpu_memory['fast']:11.0f}"
        )
    if compiled is not None:
        for key, r in compiled.items():
            if key == "closed_loop_max_abs_diff":
                continue
            print(
                f"{key + ', reference under torch.compile':44s} {r['reference_s'] * 1e3:10.1f}ms "
                f"{r['compiled_s'] * 1e3:10.1f}ms {r['ratio']:7.2f}x (first call {r['first_call_s']:.1f} s)"
            )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2))
    print(f"\nwritten {out}")
    return report


def run() -> None:
    """Console entry point ``pvmdnn-benchmark``."""
    run_script(main)


if __name__ == "__main__":  # the peak-RSS child process: python -m pvmdnn.commands.benchmark --rss-child ...
    main()

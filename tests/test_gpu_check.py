"""benchmarks/gpu_check.sh on its CPU path, and the clear failures where CUDA is asked for but absent."""

from __future__ import annotations

import json
import os
import subprocess
import sys

from conftest import ROOT

SCRIPT = ROOT / "benchmarks" / "gpu_check.sh"


def run(cmd: list[str], **env: str) -> subprocess.CompletedProcess:
    """``cmd`` in the checkout with this interpreter as PYTHON, the outer run's PVMDNN_TEST_DEVICE dropped."""
    full = {k: v for k, v in os.environ.items() if k != "PVMDNN_TEST_DEVICE"}
    full |= {"OMP_NUM_THREADS": "1", "PYTHON": sys.executable, **env}
    return subprocess.run(cmd, cwd=ROOT, env=full, capture_output=True, text=True, timeout=600)


def test_gpu_check_cpu_path_runs_the_tests_and_the_benchmark_and_writes_json(tmp_path):
    out = tmp_path / "check"
    proc = run(["bash", str(SCRIPT), "--quick", "--tiny", "--no-compile", "--out", str(out)], DEVICE="cpu")
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["device"] == "cpu" and summary["gpu"] is None
    assert set(summary["steps"]) == {"tests", "benchmark"}
    assert all(s["exit_code"] == 0 for s in summary["steps"].values())
    tests = summary["tests"]
    # --quick: the partial-record fast/reference tests, Eq. (1)-(4) against numpy, two ERS conditions in one batch
    assert tests["passed"] == tests["tests"] >= 5 and tests["failed"] == []
    assert (out / "tests.xml").is_file()
    bench = json.loads((out / "benchmark.json").read_text())
    assert bench["config"]["device"] == "cpu" and bench["config"]["network"] == "tiny"
    for key in ("train_epoch", "ers_step_b1", "ers_step_b8"):
        r = bench["results"][key]
        assert r["reference_s"] > 0 and r["fast_s"] > 0
        assert summary["benchmark"]["results"][key]["ratio"] == r["ratio"]
    assert bench["closed_loop_max_abs_diff"] < 1e-4


def test_gpu_check_asked_for_cuda_without_a_gpu_stops_with_a_clear_message(tmp_path):
    out = tmp_path / "check"
    proc = run(["bash", str(SCRIPT), "--quick", "--out", str(out)], DEVICE="cuda", CUDA_VISIBLE_DEVICES="")
    assert proc.returncode == 2, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "DEVICE=cuda" in proc.stderr and "sees no CUDA device" in proc.stderr
    assert not (out / "summary.json").exists()


def test_gpu_check_refuses_an_unknown_device_or_argument():
    proc = run(["bash", str(SCRIPT)], DEVICE="tpu")
    assert proc.returncode == 64 and "DEVICE=tpu: expected cuda, cuda:N or cpu" in proc.stderr
    proc = run(["bash", str(SCRIPT), "--fast"], DEVICE="cpu")
    assert proc.returncode == 64 and "unknown argument --fast" in proc.stderr


def test_benchmark_and_the_device_tests_refuse_cuda_without_a_gpu():
    proc = run([sys.executable, "scripts/benchmark.py", "--device", "cuda", "--tiny"], CUDA_VISIBLE_DEVICES="")
    assert proc.returncode == 2 and "--device cuda: no CUDA device is visible" in proc.stderr, proc.stderr[-2000:]
    proc = run(
        [sys.executable, "-m", "pytest", "-q", "-m", "device", "tests/test_network.py"],
        CUDA_VISIBLE_DEVICES="",
        PVMDNN_TEST_DEVICE="cuda",
    )
    assert proc.returncode != 0
    assert "PVMDNN_TEST_DEVICE=cuda but torch.cuda.is_available() is False" in proc.stdout + proc.stderr

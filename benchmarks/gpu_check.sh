#!/usr/bin/env bash
# The GPU check in one command, from a checkout: the device-independent equivalence tests on the GPU,
# then scripts/benchmark.py on it (training epoch, ERS step at batch 1 and 8, reference vs fast, and the
# reference under torch.compile), all written as JSON. About 5 minutes on one GPU; installs nothing
# beyond the project (with no Python that has it, it makes .venv as `make` does).
#
#   benchmarks/gpu_check.sh [--quick] [--tiny] [--no-compile] [--out DIR]
#
#   --quick       a few of the equivalence tests and the benchmark's --quick (a smoke test)
#   --tiny        the benchmark's tiny network instead of Table 1's
#   --no-compile  leave out the torch.compile benchmark
#   --out DIR     where the JSON goes (default benchmarks/gpu_check)
#
# Environment: DEVICE (cuda, the default, or cpu: the same checks on the CPU), PYTHON (the interpreter;
# default .venv/bin/python, else python3 if it imports pvmdnn, else a new .venv), COMPILE_TIMEOUT
# (seconds the torch.compile benchmark may take, default 120).
# Writes DIR/summary.json (device, versions, every step's exit code and seconds, test counts, the
# benchmark's times and ratios), DIR/tests.xml (JUnit), DIR/benchmark.json, DIR/benchmark_compiled.json.
# Exits 1 if a test fails or the benchmark breaks (the torch.compile one is reported only); 2 if DEVICE=cuda
# and torch sees no CUDA device.
set -euo pipefail

DEVICE="${DEVICE:-cuda}"
OUT_DIR=""
QUICK=0
TINY=0
COMPILE=1
while [ $# -gt 0 ]; do
    case "$1" in
        --quick) QUICK=1 ;;
        --tiny) TINY=1 ;;
        --no-compile) COMPILE=0 ;;
        --out) OUT_DIR="${2:?--out needs a folder}"; shift ;;
        -h | --help) sed -n '2,20p' "$0"; exit 0 ;;
        *) echo "gpu_check: unknown argument $1 (see --help)" >&2; exit 64 ;;
    esac
    shift
done
case "$DEVICE" in
    cpu | cuda | cuda:[0-9]*) ;;
    *) echo "gpu_check: DEVICE=$DEVICE: expected cuda, cuda:N or cpu" >&2; exit 64 ;;
esac

[ -n "$OUT_DIR" ] && OUT_DIR="$(mkdir -p "$OUT_DIR" && cd "$OUT_DIR" && pwd)"
cd "$(dirname "$0")/.."
[ -n "$OUT_DIR" ] || OUT_DIR="$(mkdir -p benchmarks/gpu_check && cd benchmarks/gpu_check && pwd)"
export MUJOCO_GL="${MUJOCO_GL:-egl}" OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}" PYTHONUNBUFFERED=1

if [ -z "${PYTHON:-}" ]; then
    if [ -x .venv/bin/python ]; then
        PYTHON=.venv/bin/python
    elif command -v python3 >/dev/null && python3 -c "import pvmdnn, pytest" 2>/dev/null; then
        PYTHON=python3
    else
        echo "gpu_check: no Python with the project installed: making .venv as make does" >&2
        make .venv/.installed
        PYTHON=.venv/bin/python
    fi
fi
# one interpreter start checks the install and the device, and notes the versions for summary.json
set +e
"$PYTHON" - "$DEVICE" "$OUT_DIR/environment.json" <<'EOF'
import json
import sys

device, path = sys.argv[1], sys.argv[2]
try:
    import lightning
    import pytest  # noqa: F401
    import torch

    import pvmdnn  # noqa: F401
except ImportError as exc:
    print(f"gpu_check: {sys.executable} cannot import {exc.name}: install the project (pip install -e '.[dev]', "
          "or make, which makes .venv) or set PYTHON", file=sys.stderr)
    sys.exit(1)
cuda = device.startswith("cuda")
if cuda and not torch.cuda.is_available():
    print(f"gpu_check: DEVICE={device} but torch {torch.__version__} (built for CUDA {torch.version.cuda}) sees no "
          "CUDA device: run on a machine with an NVIDIA GPU and a CUDA build of torch, or DEVICE=cpu for the CPU path",
          file=sys.stderr)
    sys.exit(2)
env = {
    "device": device,
    "gpu": torch.cuda.get_device_name(int(device.partition(":")[2] or 0)) if cuda else None,
    "torch": torch.__version__,
    "cuda": torch.version.cuda,
    "lightning": lightning.__version__,
    "python": sys.version.split()[0],
}
with open(path, "w") as f:
    json.dump(env, f)
EOF
rc=$?
set -e
[ "$rc" = 0 ] || exit "$rc"
BENCH_DEVICE="${DEVICE%%:*}"
if [ "$DEVICE" != "$BENCH_DEVICE" ]; then
    export CUDA_VISIBLE_DEVICES="${DEVICE#cuda:}"  # the benchmark's "cuda" is then that GPU
    DEVICE=cuda
fi

STEPS_FILE="$OUT_DIR/steps.tsv"
: >"$STEPS_FILE"
START=$(date +%s)
step() {  # step NAME COMMAND...: run it, log its exit code and seconds; never stops the script
    local name=$1 t0 rc
    shift
    echo "== gpu_check: $name: $*"
    t0=$(date +%s)
    set +e
    "$@"
    rc=$?
    set -e
    printf '%s\t%s\t%s\n' "$name" "$rc" "$(($(date +%s) - t0))" >>"$STEPS_FILE"
    echo "== gpu_check: $name: exit $rc after $(($(date +%s) - t0)) s"
}

TESTS=(tests/test_fast.py tests/test_network.py tests/test_ers.py)
SELECT=(-m device)
if [ "$QUICK" = 1 ]; then
    SELECT=(-m device -k "partial_record or eq_1_to_4 or two_conditions_in_one_batch")
fi
rm -f "$OUT_DIR"/{tests.xml,benchmark.json,benchmark_compiled.json,summary.json}
step tests env PVMDNN_TEST_DEVICE="$DEVICE" "$PYTHON" -m pytest -q "${SELECT[@]}" \
    --junitxml="$OUT_DIR/tests.xml" "${TESTS[@]}"

BENCH=(--device "$BENCH_DEVICE" --no-rss)
[ "$TINY" = 1 ] && BENCH+=(--tiny)
QUICK_BENCH=(--quick --warmup 0)
if [ "$QUICK" = 1 ]; then
    step benchmark "$PYTHON" scripts/benchmark.py "${BENCH[@]}" "${QUICK_BENCH[@]}" --out "$OUT_DIR/benchmark.json"
else
    step benchmark "$PYTHON" scripts/benchmark.py "${BENCH[@]}" --out "$OUT_DIR/benchmark.json"
fi
if [ "$COMPILE" = 1 ]; then
    # the compiled reference at the --quick workload sizes (5 ERS iterations): compiling is most of its time
    step benchmark_compiled timeout "${COMPILE_TIMEOUT:-120}" "$PYTHON" scripts/benchmark.py "${BENCH[@]}" \
        "${QUICK_BENCH[@]}" --compile --out "$OUT_DIR/benchmark_compiled.json"
fi

"$PYTHON" - "$OUT_DIR" "$QUICK" "$(($(date +%s) - START))" <<'EOF'
import json
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

out, quick, seconds = Path(sys.argv[1]), sys.argv[2] == "1", int(sys.argv[3])
steps = {}
for line in (out / "steps.tsv").read_text().splitlines():
    name, rc, secs = line.split("\t")
    steps[name] = {"exit_code": int(rc), "seconds": int(secs)}
summary = {
    **json.loads((out / "environment.json").read_text()),
    "quick": quick,
    "seconds": seconds,
    "steps": steps,
}
xml = out / "tests.xml"
if xml.is_file():
    suite = ET.parse(xml).getroot()
    suite = suite if suite.tag == "testsuite" else suite.find("testsuite")
    counts = {k: int(suite.get(k, 0)) for k in ("tests", "failures", "errors", "skipped")}
    counts["passed"] = counts["tests"] - counts["failures"] - counts["errors"] - counts["skipped"]
    counts["failed"] = [
        f"{case.get('classname')}::{case.get('name')}"
        for case in suite.iter("testcase")
        if case.find("failure") is not None or case.find("error") is not None
    ]
    summary["tests"] = counts
for name in ("benchmark", "benchmark_compiled"):
    path = out / f"{name}.json"
    if path.is_file():
        report = json.loads(path.read_text())
        keys = ("reference_s", "fast_s", "ratio", "compiled_s")
        summary[name] = {
            "file": path.name,
            "closed_loop_max_abs_diff": report["closed_loop_max_abs_diff"],
            "results": {
                w: {k: r[k] for k in keys if k in r} for w, r in report.get("compiled_reference", report["results"]).items()
                if isinstance(r, dict)
            },
        }
(out / "summary.json").write_text(json.dumps(summary, indent=2))
print(json.dumps(summary, indent=2))
bad = [n for n, s in steps.items() if s["exit_code"] != 0 and n != "benchmark_compiled"]
compiled_rc = steps.get("benchmark_compiled", {}).get("exit_code", 0)
if compiled_rc != 0:  # an extra: reported, not a failure of the check
    why = "COMPILE_TIMEOUT passed" if compiled_rc == 124 else "see its output above"
    print(f"gpu_check: the torch.compile benchmark did not finish (exit {compiled_rc}: {why})", file=sys.stderr)
print(f"gpu_check: {'FAILED: ' + ', '.join(bad) if bad else 'tests and benchmark passed'}; {out / 'summary.json'}")
sys.exit(1 if bad else 0)
EOF

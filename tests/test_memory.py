"""pvmdnn.memory.keep_freed_memory: a rollout's large buffers are reused instead of page-faulted anew."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys

import pytest
from conftest import ROOT

CHILD = """
import json, resource, torch
from pvmdnn.memory import keep_freed_memory
from pvmdnn.network import PVMDNN, prediction_errors
applied = keep_freed_memory()
torch.set_num_threads(1)
torch.manual_seed(0)
net = PVMDNN(num_sequences=8)
vision = torch.rand(8, 41, 48, 64) * 2 - 1
motor = torch.softmax(torch.randn(8, 41, 2, 10), -1)
def step():
    r = net.rollout(net.learned_initial_internal(torch.arange(8)), 40, "closed", vision, motor)
    e_v, e_p = prediction_errors(r, vision[:, 1:], motor[:, 1:])
    (e_v + e_p).mean().backward()
for _ in range(3):  # warm-up: the heap takes a few calls to reach its steady size
    step()
faults = []  # per call: one call may still grow the heap once, so the test compares medians
for _ in range(5):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    step()
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(json.dumps({"applied": applied, "again": keep_freed_memory(), "faults": sorted(faults)[2]}))
"""


def run_child(keep: bool) -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT), PVMDNN_KEEP_FREED_MEMORY="1" if keep else "0")
    out = subprocess.run(
        [sys.executable, "-c", CHILD], capture_output=True, text=True, env=env, check=True, timeout=120
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="mallopt is glibc's")
def test_large_blocks_are_reused_without_page_faults():
    kept, default = run_child(True), run_child(False)
    assert kept["applied"] and kept["again"]
    assert not default["applied"]
    # median of five Table-1 training steps (batch 8, 40 steps): BPTT's histories are tens of MB each
    assert default["faults"] > 2_000, default  # fresh pages at every call
    assert kept["faults"] < 0.1 * default["faults"], (kept, default)

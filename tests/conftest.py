"""Shared fixtures: deterministic single-threaded torch, tiny networks and tiny data files."""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)


def _test_device() -> torch.device:
    name = os.environ.get("PVMDNN_TEST_DEVICE", "cpu")
    try:
        return torch.device(name)
    except RuntimeError:
        raise pytest.UsageError(
            f"PVMDNN_TEST_DEVICE={name!r} is not a torch device; expected cpu, cuda or cuda:N"
        ) from None


#: Where the tests marked ``device`` (device-independent equivalence tests) run: ``PVMDNN_TEST_DEVICE``,
#: default cpu (benchmarks/gpu_check.sh sets cuda). Their numbers must hold on any device.
TEST_DEVICE = _test_device()


def pytest_configure(config) -> None:
    if TEST_DEVICE.type == "cuda":
        if not torch.cuda.is_available():
            raise pytest.UsageError(
                f"PVMDNN_TEST_DEVICE={TEST_DEVICE} but torch.cuda.is_available() is False "
                f"(torch {torch.__version__}, built for CUDA {torch.version.cuda}): no CUDA device to test on"
            )
        # the equivalence tests' tolerances are float32 / float64 ones: no TF32, no nondeterministic kernels
        torch.backends.cudnn.allow_tf32 = False
        torch.backends.cuda.matmul.allow_tf32 = False
        torch.backends.cudnn.deterministic = True
        torch.backends.cudnn.benchmark = False


from pvmdnn.codec import SoftmaxCodec  # noqa: E402
from pvmdnn.config import ProprioceptivePathwayConfig, VisualPathwayConfig  # noqa: E402
from pvmdnn.network import PVMDNN  # noqa: E402


def load_script(name: str):
    """scripts/<name>.py imported as a module (the scripts are not a package)."""
    spec = importlib.util.spec_from_file_location(f"script_{name}", ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses in a script look their module up there
    spec.loader.exec_module(module)
    return module


TINY_VISUAL = VisualPathwayConfig(channels=(2, 2, 3), kernels=(3, 2, 3), strides=(1, 2, 1))
TINY_PROPRIO = ProprioceptivePathwayConfig(units=(5, 4, 3))
TINY_IMAGE = (11, 13)  # gives V_F 9x11, V_M 4x5 (output_padding 1), V_S 2x3


def tiny_network(num_sequences: int = 3, seed: int = 0, impl: str = "reference") -> PVMDNN:
    torch.manual_seed(seed)
    net = PVMDNN(TINY_IMAGE, 2, 10, num_sequences, TINY_VISUAL, TINY_PROPRIO, impl=impl)
    with torch.no_grad():  # non-zero biases and initial states so every term is exercised
        for name, p in net.named_parameters():
            if name.startswith("initial_states") or ".b_" in name:
                p.normal_(0, 0.3)
    return net


def smooth_sequences(n: int, length: int, image_size: tuple[int, int], seed: int = 0):
    """Smooth synthetic visuo-proprioceptive sequences: a blob moving with two joint angles."""
    rng = np.random.default_rng(seed)
    h, w = image_size
    t = np.arange(length)
    phase = rng.uniform(0, 2 * np.pi, size=(n, 2))
    freq = rng.uniform(0.5, 1.5, size=(n, 2))
    joints = 60 + 45 * np.sin(2 * np.pi * freq[:, None, :] * t[None, :, None] / length + phase[:, None, :])
    yy, xx = np.mgrid[:h, :w]
    cx = 1 + joints[..., 0] / 120 * (w - 3)
    cy = 1 + joints[..., 1] / 120 * (h - 3)
    blob = np.exp(-((xx - cx[..., None, None]) ** 2 + (yy - cy[..., None, None]) ** 2) / 4.0)
    vision = (blob * 1.8 - 0.9).astype(np.float32)
    motor = SoftmaxCodec().encode(joints)
    return vision, motor, joints.astype(np.float32)


@pytest.fixture
def tiny_net() -> PVMDNN:
    return tiny_network()


@pytest.fixture(scope="session")
def tiny_data_dir(tmp_path_factory) -> Path:
    """A data folder shared by the tests that run configs/tiny.yaml (simulated once per session)."""
    return tmp_path_factory.mktemp("tiny_data")


def tiny_args(tmp: Path, data_dir: Path, *extra: str) -> list[str]:
    """Command-line arguments that run configs/tiny.yaml with logs under ``tmp`` and data in ``data_dir``."""
    return [
        "--config",
        str(ROOT / "configs" / "tiny.yaml"),
        "--trainer.logger.init_args.save_dir",
        str(tmp / "runs"),
        "--data.init_args.data_dir",
        str(data_dir),
        *extra,
    ]


@pytest.fixture(scope="session")
def tiny_trained_run(tmp_path_factory, tiny_data_dir) -> Path:
    """One run folder of configs/tiny.yaml, two epochs, shared by the tests that only read a trained run."""
    from pvmdnn.commands import fit

    tmp = tmp_path_factory.mktemp("tiny_trained_run")
    cli = fit.main(tiny_args(tmp, tiny_data_dir, "--trainer.max_epochs", "2", "--test_after_fit", "false"))
    return Path(cli.trainer.logger.log_dir)

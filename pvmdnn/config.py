"""Sizes, kernels, strides and time constants of the two pathways (defaults: Table 1)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class VisualPathwayConfig:
    """Visual pathway (P-MSTRNN variant): V_F, V_M, V_S feature-map layers.

    The bottom-up connection i (V_I→V_F, V_F→V_M, V_M→V_S) is a valid convolution
    with square kernel ``kernels[i]`` and stride ``strides[i]``; its top-down twin
    (V_F→V_O, V_M→V_F, V_S→V_M) is the transposed convolution with the same kernel
    size and stride, so each layer's map size follows from the image size. The
    recurrent connection within each layer is a 'same' convolution of size
    ``recurrent_kernel`` (TF-style padding: the extra row/column at the end).

    Args:
        channels: Feature maps of (V_F, V_M, V_S). Table 1: (4, 8, 12).
        tau: Time constants τ of (V_F, V_M, V_S). Table 1: (2, 4, 8).
        kernels: Bottom-up kernel sizes. Table 1: (5, 4, 5).
        strides: Bottom-up strides. Table 1: (1, 2, 2).
        recurrent_kernel: Recurrent kernel size. Table 1: 2.
    """

    channels: tuple[int, int, int] = (4, 8, 12)
    tau: tuple[float, float, float] = (2.0, 4.0, 8.0)
    kernels: tuple[int, int, int] = (5, 4, 5)
    strides: tuple[int, int, int] = (1, 2, 2)
    recurrent_kernel: int = 2

    def __post_init__(self) -> None:
        for name in ("channels", "tau", "kernels", "strides"):
            value = tuple(getattr(self, name))
            if len(value) != 3:
                raise ValueError(f"visual.{name} needs 3 values (V_F, V_M, V_S), got {value}")
            setattr(self, name, value)
        _check_positive("visual.channels", self.channels, integer=True)
        _check_positive("visual.kernels", self.kernels, integer=True)
        _check_positive("visual.strides", self.strides, integer=True)
        _check_positive("visual.recurrent_kernel", (self.recurrent_kernel,), integer=True)
        _check_tau("visual.tau", self.tau)


@dataclass
class ProprioceptivePathwayConfig:
    """Proprioceptive pathway (MTRNN): P_F, P_M, P_S leaky-integrator neurons.

    Args:
        units: Neurons of (P_F, P_M, P_S). Table 1: (30, 20, 10).
        tau: Time constants τ of (P_F, P_M, P_S). Table 1: (2, 4, 8).
    """

    units: tuple[int, int, int] = (30, 20, 10)
    tau: tuple[float, float, float] = (2.0, 4.0, 8.0)

    def __post_init__(self) -> None:
        for name in ("units", "tau"):
            value = tuple(getattr(self, name))
            if len(value) != 3:
                raise ValueError(f"proprio.{name} needs 3 values (P_F, P_M, P_S), got {value}")
            setattr(self, name, value)
        _check_positive("proprio.units", self.units, integer=True)
        _check_tau("proprio.tau", self.tau)


def _check_positive(key: str, values: tuple, integer: bool = False) -> None:
    for v in values:
        if (integer and int(v) != v) or not v >= 1:
            raise ValueError(f"{key} must be positive integers, got {values}")


def _check_tau(key: str, values: tuple) -> None:
    for v in values:
        if not float(v) >= 1.0:
            raise ValueError(f"{key}: time constants must be >= 1 (τ=1 is no leak), got {values}")

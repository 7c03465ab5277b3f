"""Joint-angle codec: analog angles <-> groups of softmax units.

Each joint angle x is represented by S softmax units with evenly spaced
reference values r_1..r_S over [low, high] (the original release: 10
references over 0-120 degrees):

    y_i = exp(-(x - r_i)^2 / (2 σ^2)) / Σ_j exp(-(x - r_j)^2 / (2 σ^2))

Because log y_i = (2 x r_i - r_i^2) / (2 σ^2) - log Z(x), the quantity
log y_i + r_i^2 / (2 σ^2) is linear in r_i with slope x / σ^2, so decoding is
an (activity-weighted) least-squares line fit. That inverts the encoding
exactly for clean codes (no edge bias, unlike the expectation Σ y_i r_i) and
degrades gracefully for the network's predicted softmax.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch


class SoftmaxCodec:
    """Encode joint angles into softmax groups and decode them back.

    Args:
        low: Lowest reference value (degrees).
        high: Highest reference value (degrees).
        units: Number of softmax units per joint (S).
        width: Gaussian width σ in degrees; defaults to the reference spacing.
    """

    def __init__(self, low: float = 0.0, high: float = 120.0, units: int = 10, width: float | None = None) -> None:
        if units < 2:
            raise ValueError(f"codec 'units' must be >= 2, got {units}")
        if not high > low:
            raise ValueError(f"codec 'high' ({high}) must be greater than 'low' ({low})")
        if width is not None and not width > 0:
            raise ValueError(f"codec 'width' must be > 0, got {width}")
        self.low = float(low)
        self.high = float(high)
        self.units = int(units)
        self.width = float(width) if width is not None else (self.high - self.low) / (units - 1)
        self.references = np.linspace(self.low, self.high, self.units)

    def encode(self, angles: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
        """Angles (..., D) -> softmax codes (..., D, S), each row summing to 1."""
        if isinstance(angles, torch.Tensor):
            refs = torch.as_tensor(self.references, dtype=angles.dtype, device=angles.device)
            logits = -((angles.unsqueeze(-1) - refs) ** 2) / (2 * self.width**2)
            return torch.softmax(logits, dim=-1)
        angles = np.asarray(angles, dtype=np.float64)
        logits = -((angles[..., None] - self.references) ** 2) / (2 * self.width**2)
        logits -= logits.max(axis=-1, keepdims=True)
        e = np.exp(logits)
        return (e / e.sum(axis=-1, keepdims=True)).astype(np.float32)

    def decode(self, codes: np.ndarray | torch.Tensor, eps: float = 1e-12) -> np.ndarray | torch.Tensor:
        """Softmax codes (..., D, S) -> angles (..., D) in degrees.

        Weighted least squares of z_i = log y_i + r_i^2 / (2 σ^2) on r_i with
        weights y_i; the slope times σ^2 is the angle.
        """
        is_torch = isinstance(codes, torch.Tensor)
        y = codes.detach().double().cpu().numpy() if is_torch else np.asarray(codes, dtype=np.float64)
        if y.shape[-1] != self.units:
            raise ValueError(f"codes have {y.shape[-1]} units on the last axis, codec expects {self.units}")
        r = self.references
        z = np.log(np.clip(y, eps, None)) + r**2 / (2 * self.width**2)
        w = np.clip(y, 0.0, None)
        w = w / np.clip(w.sum(axis=-1, keepdims=True), eps, None)
        r_mean = (w * r).sum(-1, keepdims=True)
        z_mean = (w * z).sum(-1, keepdims=True)
        cov = (w * (r - r_mean) * (z - z_mean)).sum(-1)
        var = (w * (r - r_mean) ** 2).sum(-1)
        angles = cov / np.clip(var, eps, None) * self.width**2
        if is_torch:
            return torch.as_tensor(angles, dtype=codes.dtype, device=codes.device)
        return angles

    @property
    def kwargs(self) -> dict[str, Any]:
        """``low``, ``high``, ``units``, ``width``: the keyword arguments that rebuild this codec."""
        return {"low": self.low, "high": self.high, "units": self.units, "width": self.width}

    def as_array(self) -> np.ndarray:
        """(4,) float64 [low, high, units, width]: the ``codec`` array of a sequence file."""
        return np.array([self.low, self.high, self.units, self.width], dtype=np.float64)

    @classmethod
    def from_array(cls, values: np.ndarray) -> SoftmaxCodec:
        """Inverse of :meth:`as_array`."""
        low, high, units, width = (float(x) for x in np.asarray(values, dtype=np.float64).reshape(4))
        if units != round(units):
            raise ValueError(f"codec 'units' must be a whole number, got {units}")
        return cls(low, high, int(round(units)), width)

    def __repr__(self) -> str:
        return f"SoftmaxCodec(low={self.low}, high={self.high}, units={self.units}, width={self.width:.4g})"


class CodecFitError(ValueError):
    """The codes are not a Gaussian softmax over evenly spaced references."""


@dataclass
class CodecFit:
    """What :func:`fit_codec` found.

    Attributes:
        codec: The codec with the fitted width σ over the given range.
        residual: RMS of the quadratic fit's residual in log y, weighted by y² (0 for exact codes).
        rows: Softmax groups (one joint at one step) used in the fit.
        peak_outside: Fraction of those groups whose fitted angle lies more than one reference spacing
            outside [low, high].
    """

    codec: SoftmaxCodec
    residual: float
    rows: int
    peak_outside: float

    def describe(self) -> str:
        c = self.codec
        return (
            f"Gaussian softmax over {c.units} evenly spaced references {c.low:g}..{c.high:g}, fitted width "
            f"σ = {c.width:.4g} (reference spacing {(c.high - c.low) / (c.units - 1):.4g}), log-residual "
            f"{self.residual:.2e} over {self.rows} groups"
        )


def fit_codec(
    codes: np.ndarray,
    low: float = 0.0,
    high: float = 120.0,
    min_code: float = 1e-4,
    max_residual: float = 0.05,
) -> CodecFit:
    """Fit the Gaussian width σ of softmax codes from the codes themselves.

    For y_i = exp(-(x - r_i)^2 / (2σ^2)) / Z(x) with r_i = low + i Δ (i = 0..S-1, Δ the spacing),
    log y_i = -Δ² i² / (2σ²) + (x Δ / σ²) i + const(x): quadratic in the index i with one curvature
    a = -Δ² / (2σ²) shared by every group. The fit is least squares of log y_i on (i², i, 1), with the
    linear and constant terms free per group and a shared; only units with y_i >= ``min_code`` enter
    (recorded codes are often rounded), weighted by y_i² (the rounding error of log y_i is about
    δ / y_i). A residual above ``max_residual`` means the log codes are not one parabola in the
    index: not a Gaussian softmax, or references not evenly spaced. The range itself cannot be read
    from the codes (only σ / Δ can): it is the configured [low, high]; groups whose fitted angle lies
    well outside it point to a wrong range.

    Args:
        codes: (..., S) softmax groups.
        low: Lowest reference angle.
        high: Highest reference angle.
        min_code: Smallest code value used in the fit.
        max_residual: Largest weighted RMS residual of log y accepted.

    Returns:
        A :class:`CodecFit`.

    Raises:
        CodecFitError: naming what is wrong (too few usable units, no negative curvature, a residual
            above ``max_residual``).
    """
    y = np.asarray(codes, dtype=np.float64)
    units = y.shape[-1]
    if units < 3:
        raise CodecFitError(f"a width needs at least 3 softmax units per group to fit, got {units}")
    y = y.reshape(-1, units)
    idx = np.arange(units, dtype=np.float64)
    use = y >= min_code  # (R, S)
    rows = use.sum(1) >= 3
    if rows.sum() == 0:
        raise CodecFitError(
            f"no softmax group has 3 or more units >= {min_code:g}: the codes are one-hot or too sharp to fit a width"
        )
    y, use = y[rows], use[rows]
    w = np.where(use, y**2, 0.0)  # (R, S)
    ly = np.log(np.where(use, y, 1.0))
    # project out each group's (i, 1) part, weighted: residual maker of the weighted LS on [i, 1]
    sw = w.sum(1, keepdims=True)
    mi = (w * idx).sum(1, keepdims=True) / sw
    di = idx - mi  # (R, S)
    vi = (w * di**2).sum(1, keepdims=True)
    vi_safe = np.where(vi > 0, vi, 1.0)

    def residualise(z: np.ndarray) -> np.ndarray:
        mz = (w * z).sum(1, keepdims=True) / sw
        dz = z - mz
        return dz - di * (w * di * dz).sum(1, keepdims=True) / vi_safe

    q = residualise(np.broadcast_to(idx**2, y.shape).copy())
    r = residualise(ly)
    den = float((w * q * q).sum())
    if not den > 0:
        raise CodecFitError("the usable units do not determine a curvature (all groups too narrow)")
    a = float((w * q * r).sum()) / den
    res = r - a * q
    residual = math.sqrt(float((w * res**2).sum()) / float(w.sum()))  # weighted RMS of log y
    if not a < 0:
        raise CodecFitError(f"log codes are not concave in the reference index (curvature {a:.3g} >= 0)")
    if not residual <= max_residual:
        raise CodecFitError(
            f"log codes are not quadratic in the reference index (weighted RMS residual {residual:.3g} > "
            f"{max_residual:g}): not a Gaussian softmax over evenly spaced references"
        )
    spacing = (float(high) - float(low)) / (units - 1)
    sigma_index = math.sqrt(-1.0 / (2.0 * a))
    codec = SoftmaxCodec(low, high, units, sigma_index * spacing)
    # fitted peak (angle) of each group, in index units: -b / (2a) with b the linear term
    b = (w * di * (ly - a * idx**2)).sum(1) / vi_safe[:, 0]
    peak = -b / (2 * a)
    outside = float(np.mean((peak < -1.0) | (peak > units)))
    return CodecFit(codec, residual, int(rows.sum()), outside)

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

    def __repr__(self) -> str:
        return f"SoftmaxCodec(low={self.low}, high={self.high}, units={self.units}, width={self.width:.4g})"

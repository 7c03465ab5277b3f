"""Fast rollouts of P-VMDNN: the same Eq. (1)-(4) as :meth:`PVMDNN.step`, fewer and larger ops.

:func:`fast_rollout` runs a whole rollout (forward and BPTT) as one ``autograd.Function``:

* **Manual BPTT.** The forward loop runs without autograd and keeps only what BPTT needs
  (the activations of every step, in preallocated time-major buffers). The backward loop
  propagates gradients through the states step by step with input-gradient ops only;
  the gradients of the weights, which are shared across time, are computed *once* after
  the loop, each by one batched op over all B·T steps (``convolution_backward`` with only
  the weight output, or a matmul). When the weights are frozen (ERS) they are skipped.
* **Space-to-depth layout.** V_F (and the images) are stored in blocks of
  ``s1 x s1`` pixels (``pixel_unshuffle``; ``s1`` the V_F→V_M stride), so V_F, V_M and the
  images live on one grid and every visual term is a *stride-1* convolution with a
  derived ("blocked") kernel gathered from the network's kernels. The terms that feed one
  layer from maps of the same grid are fused into one convolution over a buffer holding
  both sources (recurrent + top-down into V_F, bottom-up + recurrent into V_M). Maps whose
  size is not a multiple of the block are padded and masked.
* **Folded constants.** The stored states are ``ũ = 4u/3`` and ``w = tanh(ũ/2) = 2σ(ũ) - 1
  = v/1.7159`` (on this CPU ``sigmoid`` is several times cheaper than ``tanh``); 1/τ, 2/3
  and 1.7159 are folded into the derived weights and biases, so a layer update is a conv,
  an add and the activation. The proprioceptive matmuls are one block matrix.
* **Buffers** are time-major and allocated once per call; the fused conv inputs are single
  slots whose pad borders are zeroed once. From batch 4 on they are ``channels_last``
  (oneDNN's fast kernels for few channels); below, plain NCHW, where PyTorch's native
  kernels win (batch 1: ERS). Weight gradients read the canonical histories directly
  (symmetric padding, larger kernel, slice), so no padded copy of a history is made.
* **BPTT variables** are q = 2 dL/d(drive): with tanh(ũ/2)' = (1 - w²)/2 a layer's backward
  step is one ``tanh_backward`` and one add written straight into the stored slot; the
  halves sit in the adjoint kernels.
* The visual output is produced directly as (B, T, H, W) (one permute-copy) and its
  gradient converted back once; convolutions with full padding run as transposed ones.

All derived weights are computed from the parameters in every call with differentiable
ops (index gathers, concatenations, scalings), so nothing goes stale and autograd carries
the weight gradients back to the raw kernels. Outputs are converted back to the layout of
the reference (:class:`~pvmdnn.network.Rollout`) with differentiable ops too.

Any configuration of :class:`~pvmdnn.config.VisualPathwayConfig` is covered (maps whose size
is not a multiple of the block are zero-padded and masked). Only standard ops are used, so
CUDA works too (not benchmarked here: no GPU was available).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor

from pvmdnn.memory import keep_freed_memory
from pvmdnn.states import LAYERS, PROPRIO_LAYERS, Rollout, State

A = 1.7159  # LeCun's tanh amplitude
G = 4.0 / 3.0  # twice its slope: the stored state is ũ = 4u/3 and w = tanh(ũ/2) = 2σ(ũ) - 1 = v/A

_conv_bwd = torch.ops.aten.convolution_backward
_tanh_bwd = torch.ops.aten.tanh_backward


# ---------------------------------------------------------------------------- geometry
def _taps_1d(kind: str, k: int, s: int, f_in: int, f_out: int, pad_lo: int) -> list[tuple[int, int, int, int]]:
    """(output phase, input phase, block offset J-I, original tap) of a 1-D conv in blocked form.

    ``conv``: out[p] = Σ_k w[k] in[s p + k - pad_lo], needs f_in = s f_out.
    ``convT``: out[s q + k] += w[k] in[q], needs f_out = s f_in.
    """
    taps = []
    if kind == "conv":
        assert f_in == s * f_out
        for a in range(f_out):
            for kk in range(k):
                d = s * a + kk - pad_lo
                taps.append((a, d % f_in, d // f_in, kk))
    else:
        assert f_out == s * f_in
        for a in range(f_out):
            for ai in range(f_in):
                for kk in range(k):
                    num = s * ai + kk - a  # = f_out (I - J)
                    if num % f_out == 0:
                        taps.append((a, ai, -(num // f_out), kk))
    return taps


@dataclass
class _Source:
    """One term of a fused stride-1 convolution: original kernel -> blocked kernel slice."""

    weight: str  # key of the raw kernel in the weights dict
    kind: str  # "conv" (weight (Cout, Cin, k, k)) or "convT" (weight (Cin, Cout, k, k))
    c_in: int
    f_in: int
    taps: tuple[list, list]  # rows, cols: _taps_1d
    omin: tuple[int, int] = (0, 0)
    omax: tuple[int, int] = (0, 0)


@dataclass
class _Group:
    """A fused stride-1 convolution: out[I] = Σ_src Σ_m W_src[m] src[I + omin_src + m]."""

    sources: list[_Source]
    c_out: int
    f_out: int
    out_size: tuple[int, int]  # blocked output grid
    taps: tuple[int, int] = (1, 1)  # M (rows, cols)
    index: Tensor | None = None  # gather index into cat(flat kernels, [0]), shape of the blocked kernel
    ch_off: list[int] = field(default_factory=list)  # input-channel offset of each source in the buffer

    @property
    def buf_size(self) -> tuple[int, int]:
        return (self.out_size[0] + self.taps[0] - 1, self.out_size[1] + self.taps[1] - 1)

    @property
    def c_in(self) -> int:
        return sum(s.c_in * s.f_in**2 for s in self.sources)


def _build_group(
    sources: list[_Source], c_out: int, f_out: int, out_size: tuple[int, int], shapes: dict[str, tuple[int, ...]]
) -> _Group:
    for s in sources:
        s.omin = tuple(min(t[2] for t in s.taps[d]) for d in range(2))
        s.omax = tuple(max(t[2] for t in s.taps[d]) for d in range(2))
    taps = tuple(max(s.omax[d] - s.omin[d] + 1 for s in sources) for d in range(2))
    g = _Group(sources, c_out, f_out, out_size, taps)
    total = sum(math.prod(shapes[s.weight]) for s in sources)
    index = torch.full((c_out * f_out**2, g.c_in, taps[0], taps[1]), total, dtype=torch.long)
    base, ch = 0, 0
    for s in sources:
        shp = shapes[s.weight]
        g.ch_off.append(ch)
        for o in range(c_out):
            for c in range(s.c_in):
                for ah, aih, oh, kh in s.taps[0]:
                    for aw, aiw, ow, kw in s.taps[1]:
                        ob = (o * f_out + ah) * f_out + aw
                        ib = ch + (c * s.f_in + aih) * s.f_in + aiw
                        if s.kind == "conv":
                            flat = ((o * shp[1] + c) * shp[2] + kh) * shp[3] + kw
                        else:
                            flat = ((c * shp[1] + o) * shp[2] + kh) * shp[3] + kw
                        mh, mw = oh - s.omin[0], ow - s.omin[1]
                        assert index[ob, ib, mh, mw] == total
                        index[ob, ib, mh, mw] = base + flat
        base += math.prod(shp)
        ch += s.c_in * s.f_in**2
    g.index = index
    return g


def _region(src_size: tuple[int, int], omin: tuple[int, int], buf: tuple[int, int]):
    """Where a source of blocked size src_size sits in a buffer: (src slices, buffer slices)."""
    s_sl, b_sl = [], []
    for d in range(2):
        off = -omin[d]  # buffer row = src row + off
        lo = max(0, -off)
        hi = min(src_size[d], buf[d] - off)
        s_sl.append(slice(lo, hi))
        b_sl.append(slice(lo + off, hi + off))
    return tuple(s_sl), tuple(b_sl)


def _pad_conv(x: Tensor, w: Tensor, pads: tuple[int, int, int, int], bias: Tensor | None = None) -> Tensor:
    """conv2d(F.pad(x, (left, right, top, bottom)), w) with negative pads as crops; no copy when symmetric."""
    left, right, top, bottom = pads
    ph, pw = max(top, bottom, 0), max(left, right, 0)
    y = F.conv2d(x, w, bias, padding=(ph, pw))
    # y covers rows -ph.. of the padded-by-ph input; crop to the requested padding
    r0, c0 = ph - top, pw - left
    kh, kw = w.shape[2], w.shape[3]
    rows = x.shape[2] + top + bottom - kh + 1
    cols = x.shape[3] + left + right - kw + 1
    if r0 == 0 and c0 == 0 and rows == y.shape[2] and cols == y.shape[3]:
        return y
    return y[:, :, r0 : r0 + rows, c0 : c0 + cols]


def _is_full(pads: tuple[int, int, int, int], w: Tensor) -> bool:
    """Whether a padding is the full one (k-1 on every side) of kernel w."""
    mh, mw = w.shape[2] - 1, w.shape[3] - 1
    return pads == (mw, mw, mh, mh)


def _flipT(w: Tensor) -> Tensor:
    """Kernel of the adjoint of a stride-1 conv: swap in/out channels and flip."""
    return w.flip(2, 3).transpose(0, 1).contiguous()


def _blocked(x: Tensor, f: int, size: tuple[int, int]) -> Tensor:
    """(N, C, H, W) -> (N, C f², Hb, Wb), zero-padded to the blocked grid ``size``."""
    ph, pw = size[0] * f - x.shape[-2], size[1] * f - x.shape[-1]
    if ph or pw:
        x = F.pad(x, (0, pw, 0, ph))
    return F.pixel_unshuffle(x, f) if f > 1 else x


def _unblocked(x: Tensor, f: int, size: tuple[int, int]) -> Tensor:
    """Inverse of :func:`_blocked` (crop to ``size``)."""
    if f > 1:
        x = F.pixel_shuffle(x, f)
    if x.shape[-2] != size[0] or x.shape[-1] != size[1]:
        x = x[..., : size[0], : size[1]]
    return x


# ---------------------------------------------------------------------------- plan
class Plan:
    """Everything about a network's geometry that does not depend on the weights' values."""

    def __init__(self, net) -> None:
        vis, pro = net.visual, net.proprio
        cfg = vis.config
        c_f, c_m, c_s = cfg.channels
        k0, k1, k2 = cfg.kernels
        s0, s1, s2 = cfg.strides
        r = cfg.recurrent_kernel
        self.c = (c_f, c_m, c_s)
        self.k = (k0, k1, k2)
        self.s = (s0, s1, s2)
        self.image = vis.image_size
        self.sz_f, self.sz_m, self.sz_s = vis.map_sizes["VF"], vis.map_sizes["VM"], vis.map_sizes["VS"]
        self.op_sm = vis.output_padding["sm"]
        self.tau_v = tuple(vis.tau[k] for k in ("VF", "VM", "VS"))
        self.tau_p = tuple(pro.tau[k] for k in PROPRIO_LAYERS)
        self.units = tuple(pro.units[k] for k in PROPRIO_LAYERS)
        self.n_in = pro.num_joints * pro.softmax_units
        self.joints, self.softmax = pro.num_joints, pro.softmax_units
        f = s1  # V_F blocking: V_F -> V_M becomes stride 1
        fx = s0 * s1  # image blocking
        self.f, self.fx = f, fx
        self.cfb = c_f * f * f  # V_F channels in blocked form
        self.n_p = sum(self.units)  # proprioceptive context neurons
        self.alpha_v = tuple(1.0 - 1.0 / t for t in self.tau_v)  # leaks of V_F, V_M, V_S
        self.bf = (-(-self.sz_f[0] // f), -(-self.sz_f[1] // f))  # blocked V_F grid
        self.bx = (-(-self.image[0] // fx), -(-self.image[1] // fx))  # blocked image grid
        self.mask_f = (self.bf[0] * f, self.bf[1] * f) != tuple(self.sz_f)
        rlo = (r - 1) // 2
        shapes = {
            n: tuple(p.shape)
            for n, p in (
                ("k_in", vis.k_in),
                ("k_fm", vis.k_fm),
                ("k_mf", vis.k_mf),
                ("k_out", vis.k_out),
                ("k_rec_f", vis.k_rec_f),
                ("k_rec_m", vis.k_rec_m),
                ("k_rec_s", vis.k_rec_s),
            )
        }

        def src(weight, kind, c_in, f_in, k, s, f_out, pad_lo):
            t = _taps_1d(kind, k, s, f_in, f_out, pad_lo)
            return _Source(weight, kind, c_in, f_in, (t, list(t)))

        # V_F drive: recurrent (same conv in V_F) + top-down (transposed conv from V_M)
        self.g_f = _build_group(
            [src("k_rec_f", "conv", c_f, f, r, 1, f, rlo), src("k_mf", "convT", c_m, 1, k1, s1, f, 0)],
            c_f,
            f,
            self.bf,
            shapes,
        )
        # V_M drive: bottom-up (conv from V_F, stride s1) + recurrent
        self.g_m = _build_group(
            [src("k_fm", "conv", c_f, f, k1, s1, 1, 0), src("k_rec_m", "conv", c_m, 1, r, 1, 1, rlo)],
            c_m,
            1,
            self.sz_m,
            shapes,
        )
        # V_I -> V_F (conv, stride s0)
        self.g_in = _build_group([src("k_in", "conv", 1, fx, k0, s0, f, 0)], c_f, f, self.bf, shapes)
        # V_F -> V_O (transposed conv, stride s0)
        self.g_out = _build_group([src("k_out", "convT", c_f, f, k0, s0, fx, 0)], 1, fx, self.bx, shapes)
        # V_S recurrent: native same conv
        self.g_s = _build_group([src("k_rec_s", "conv", c_s, 1, r, 1, 1, rlo)], c_s, 1, self.sz_s, shapes)
        # Placement of the sources in the fused buffers.
        self.reg_f = [
            _region(self.bf, self.g_f.sources[0].omin, self.g_f.buf_size),
            _region(self.sz_m, self.g_f.sources[1].omin, self.g_f.buf_size),
        ]
        self.reg_m = [
            _region(self.bf, self.g_m.sources[0].omin, self.g_m.buf_size),
            _region(self.sz_m, self.g_m.sources[1].omin, self.g_m.buf_size),
        ]
        # Paddings (left, right, top, bottom) of the single-source groups on their plain source.
        self.pad_in = self._pads(self.g_in, self.bx)
        self.pad_out = self._pads(self.g_out, self.bf)
        self.pad_s = self._pads(self.g_s, self.sz_s)
        # Adjoint paddings: (M-1-lo, M-1-hi)
        self.apad_in = self._adj_pads(self.g_in, self.pad_in)
        self.apad_out = self._adj_pads(self.g_out, self.pad_out)
        self.apad_s = self._adj_pads(self.g_s, self.pad_s)
        self.op_ms = ((self.sz_m[0] - k2) % s2, (self.sz_m[1] - k2) % s2)
        # BPTT: the gradients of V_F and V_M from the drive gradients of V_F and V_M are again a
        # pair of fused stride-1 convs, over buffers holding both drive gradients.
        self.adj_f = self._adjoint([(self.g_f, 0), (self.g_m, 0)], self.bf)
        self.adj_m = self._adjoint([(self.g_f, 1), (self.g_m, 1)], self.sz_m)
        self.mask: Tensor | None = None
        if self.mask_f:
            m = torch.zeros(1, 1, self.bf[0] * f, self.bf[1] * f)
            m[..., : self.sz_f[0], : self.sz_f[1]] = 1.0
            self.mask = _blocked(m, f, self.bf).repeat(1, c_f, 1, 1)  # channel c f² + phase
        self._dev_cache: dict = {}

    @staticmethod
    def _adjoint(contribs: list[tuple[_Group, int]], out_size: tuple[int, int]) -> dict:
        omins = [tuple(-g.sources[i].omin[d] - g.taps[d] + 1 for d in range(2)) for g, i in contribs]
        taps = tuple(max(g.taps[d] for g, _ in contribs) for d in range(2))
        buf = (out_size[0] + taps[0] - 1, out_size[1] + taps[1] - 1)
        regions = [_region(g.out_size, om, buf) for (g, _), om in zip(contribs, omins)]
        return {"contribs": contribs, "taps": taps, "buf": buf, "regions": regions}

    @staticmethod
    def _pads(g: _Group, src_size: tuple[int, int]) -> tuple[int, int, int, int]:
        (s,) = g.sources
        top, left = -s.omin[0], -s.omin[1]
        bottom = g.buf_size[0] - src_size[0] - top
        right = g.buf_size[1] - src_size[1] - left
        return (left, right, top, bottom)

    @staticmethod
    def _adj_pads(g: _Group, pads: tuple[int, int, int, int]) -> tuple[int, int, int, int]:
        left, right, top, bottom = pads
        mh, mw = g.taps
        return (mw - 1 - left, mw - 1 - right, mh - 1 - top, mh - 1 - bottom)

    def on(self, like: Tensor) -> dict[str, Tensor]:
        key = (like.device, like.dtype)
        if key not in self._dev_cache:
            d = {n: getattr(self, n).index.to(like.device) for n in ("g_f", "g_m", "g_in", "g_out", "g_s")}
            if self.mask is not None:
                d["mask"] = self.mask.to(like)
            d["al_p"] = torch.cat([like.new_full((n,), 1.0 - 1.0 / t) for n, t in zip(self.units, self.tau_p)])
            self._dev_cache[key] = d
        return self._dev_cache[key]


def _plan(net) -> Plan:
    key = (
        net.visual.image_size,
        repr(net.visual.config),
        repr(net.proprio.config),
        net.proprio.num_joints,
        net.proprio.softmax_units,
    )
    cache = net.__dict__.setdefault("_fast_plan_cache", {})
    if key not in cache:
        cache[key] = Plan(net)
    return cache[key]


# ---------------------------------------------------------------------------- derived weights
WEIGHT_NAMES = (
    "W_f",
    "b_f",
    "W_m",
    "b_m",
    "W_in",
    "W_out",
    "b_out",
    "W_s",
    "b_s",
    "W_ms",
    "W_sm",
    "K_p2v",
    "K_v2p",
    "W_p",
    "b_p",
    "W_mo",
    "b_mo",
)


def _gather(index: Tensor, kernels: list[Tensor]) -> Tensor:
    flat = torch.cat([k.reshape(-1) for k in kernels] + [kernels[0].new_zeros(1)])
    return flat[index]


def derived_weights(net, plan: Plan) -> dict[str, Tensor]:
    """The scaled, blocked and fused weights of one call (differentiable in the parameters)."""
    vis, pro = net.visual, net.proprio
    idx = plan.on(vis.b_f)
    tf, tm, ts = plan.tau_v
    cf, cm, cs = (A * G / t for t in plan.tau_v)  # weight on w = v / A of a drive of ũ = G u
    f, fx = plan.f, plan.fx
    out = {}
    out["W_f"] = _gather(idx["g_f"], [vis.k_rec_f * cf, vis.k_mf * cf])
    out["b_f"] = (vis.b_f * (G / tf)).repeat_interleave(f * f)
    out["W_m"] = _gather(idx["g_m"], [vis.k_fm * cm, vis.k_rec_m * cm])
    out["b_m"] = vis.b_m * (G / tm)
    out["W_in"] = _gather(idx["g_in"], [vis.k_in * (G / tf)])
    out["W_out"] = _gather(idx["g_out"], [vis.k_out * (2.0 * A)])  # x = tanh(pre) = 2σ(2 pre) - 1
    out["b_out"] = (vis.b_out * 2.0).repeat_interleave(fx * fx)
    out["W_s"] = _gather(idx["g_s"], [vis.k_rec_s * cs])
    out["b_s"] = vis.b_s * (G / ts)
    out["W_ms"] = vis.k_ms * cs
    out["W_sm"] = vis.k_sm * cm
    n_s = pro.units["PS"]
    hs, ws = plan.sz_s
    out["K_p2v"] = net.k_p2v.reshape(n_s, -1) * cs  # (N_S, C_S H_S W_S), applied to w_PS
    tpf, tpm, tps = plan.tau_p
    out["K_v2p"] = net.k_v2p.reshape(n_s, -1).t() * (A * G / tps)  # (C_S H_S W_S, N_S), applied to w_S
    # Proprioceptive block matrix: [w_F, w_M, w_S, P] -> drives of [F, M, S] (ũ units).
    n_f, n_m, n_ps = plan.units
    z = vis.b_f.new_zeros
    sf, sm, ss = A * G / tpf, A * G / tpm, A * G / tps
    row_f = torch.cat([pro.w_ff * sf, pro.w_mf * sf, z(n_f, n_ps), pro.w_in * (G / tpf)], 1)
    row_m = torch.cat([pro.w_fm * sm, pro.w_mm * sm, pro.w_sm * sm, z(n_m, plan.n_in)], 1)
    row_s = torch.cat([z(n_ps, n_f), pro.w_ms * ss, pro.w_ss * ss, z(n_ps, plan.n_in)], 1)
    out["W_p"] = torch.cat([row_f, row_m, row_s], 0)  # (N, N + n_in)
    out["b_p"] = torch.cat([pro.b_f * (G / tpf), pro.b_m * (G / tpm), pro.b_s * (G / tps)])
    out["W_mo"] = pro.w_out * A  # (n_in, N_F) on w_PF
    out["b_mo"] = pro.b_out
    return out


# ---------------------------------------------------------------------------- the function
CHANNELS_LAST_MIN_BATCH = 4  # oneDNN's channels_last kernels win from about this batch size on


def _cl(ref: Tensor, *shape: int, zero: bool = False, cl: bool = True) -> Tensor:
    """(…, C, H, W) buffer whose trailing three dims are channels_last (or plain NCHW)."""
    if not cl:
        return (ref.new_zeros if zero else ref.new_empty)(*shape)
    *lead, c, h, w = shape
    x = (ref.new_zeros if zero else ref.new_empty)(*lead, h, w, c)
    n = len(lead)
    return x.permute(*range(n), n + 2, n, n + 1)


def _to_image(x: Tensor, fx: int, size: tuple[int, int]) -> Tensor:
    """Blocked frames (T, B, fx², Hb, Wb) -> contiguous images (B, T, H, W) in one copy."""
    T, B, _, hb, wb = x.shape
    y = x.unflatten(2, (fx, fx)).permute(1, 0, 4, 2, 5, 3).reshape(B, T, hb * fx, wb * fx)
    if tuple(y.shape[2:]) != tuple(size):
        y = y[:, :, : size[0], : size[1]].contiguous()
    return y


def _from_image(g: Tensor, fx: int, like: Tensor) -> Tensor:
    """Inverse of :func:`_to_image` (zero in the padding), into a buffer laid out like ``like``."""
    T, B, _, hb, wb = like.shape
    if tuple(g.shape[2:]) != (hb * fx, wb * fx):
        g = F.pad(g, (0, wb * fx - g.shape[3], 0, hb * fx - g.shape[2]))
    g = g.reshape(B, T, hb, fx, wb, fx)
    if like.stride(2) == 1:  # channels_last slices: memory (T, B, Hb, Wb, fx, fx)
        return g.permute(1, 0, 2, 4, 3, 5).reshape(T, B, hb, wb, fx * fx).permute(0, 1, 4, 2, 3)
    return g.permute(1, 0, 3, 5, 2, 4).reshape(T, B, fx * fx, hb, wb)


def _act(u: Tensor, out: Tensor) -> Tensor:
    """out = tanh(u/2) = 2σ(u) - 1 (three cheap passes are faster than one tanh here)."""
    return torch.sigmoid(u, out=out).mul_(2.0).sub_(1.0)


def _leak_bwd(g: Tensor, w: Tensor, q_next: Tensor | None, alpha: float, out: Tensor) -> Tensor:
    """q = (1 - w²) g + α q_next: twice the gradient of a layer's drive, into ``out``."""
    tb = _tanh_bwd(g, w)
    if q_next is None:
        return out.copy_(tb)
    return torch.add(tb, q_next, alpha=alpha, out=out)


def _conv_fn(w: Tensor, pads: tuple[int, int, int, int], bias: Tensor | None = None):
    """x -> conv2d(F.pad(x, pads), w) + bias, as the cheapest call (valid / full / general)."""
    if pads == (0, 0, 0, 0):
        return lambda x: F.conv2d(x, w, bias)
    if _is_full(pads, w):  # full padding: the transposed conv of the flipped kernel is faster
        wt = _flipT(w)
        return lambda x: F.conv_transpose2d(x, wt, bias)
    return lambda x: _pad_conv(x, w, pads, bias)


def _strided_conv_fn(w: Tensor, stride: int, native: bool):
    """x -> conv2d(x, w, stride=stride); the native (im2col) kernel for small batches.

    At batch 1 oneDNN's strided conv of V_M into V_S takes about three times as long as the native one.
    """
    k, st = list(w.shape[2:]), [stride, stride]
    if native:
        return lambda x: torch.ops.aten._slow_conv2d_forward(x, w, k, None, st, [0, 0])
    return lambda x: F.conv2d(x, w, stride=stride)


def _convT_fn(w: Tensor, stride: int, output_padding, native: bool):
    """x -> conv_transpose2d(x, w, stride, output_padding); the native kernel for small batches."""
    k = list(w.shape[2:])
    st, op = [stride, stride], list(output_padding)
    if native:
        return lambda x: torch.ops.aten.slow_conv_transpose2d(x, w, k, None, st, [0, 0], op, [1, 1])
    return lambda x: F.conv_transpose2d(x, w, stride=stride, output_padding=tuple(op))


def _zero_outside(buf: Tensor, ch: slice, region: tuple[slice, slice]) -> None:
    """Zero buf[..., ch, :, :] outside the spatial region (the pad borders of a fused input)."""
    rs, cs = region
    b = buf[..., ch, :, :]
    b[..., : rs.start, :] = 0
    b[..., rs.stop :, :] = 0
    b[..., rs, : cs.start] = 0
    b[..., rs, cs.stop :] = 0


def _fused_buffer(ref: Tensor, B: int, chans: list[int], buf: tuple[int, int], regions, cl: bool) -> Tensor:
    """One input buffer of a fused conv, with the borders around each source zeroed once."""
    z = _cl(ref, B, sum(chans), *buf, cl=cl)
    c0 = 0
    for c, (_, b_sl) in zip(chans, regions):
        _zero_outside(z, slice(c0, c0 + c), b_sl)
        c0 += c
    return z


def _filler(z: Tensor, chans: list[int], regions, sizes):
    """A function copying its sources into their (fixed) places in the fused buffer z."""
    dsts, srcs, c0 = [], [], 0
    for c, (s_sl, b_sl), size in zip(chans, regions, sizes):
        dsts.append(z[(slice(None), slice(c0, c0 + c)) + b_sl])
        srcs.append(None if _full(s_sl, size) else (slice(None), slice(None)) + s_sl)
        c0 += c

    def fill(parts) -> None:
        for d, s_sl, x in zip(dsts, srcs, parts):
            d.copy_(x if s_sl is None else x[s_sl])

    return fill


def _full(src_sl: tuple[slice, slice], size: tuple[int, int]) -> bool:
    return all(s.start == 0 and s.stop == n for s, n in zip(src_sl, size))


def _adjoint_weight(plan: Plan, adj: dict, W: dict[str, Tensor]) -> Tensor:
    """Kernel of a fused adjoint conv: flipped, transposed slices of the forward kernels."""
    cfb = plan.cfb
    parts = []
    for g, i in adj["contribs"]:
        w = W["W_f"] if g is plan.g_f else W["W_m"]
        ch = slice(0, cfb) if i == 0 else slice(cfb, None)
        a = _flipT(w[:, ch])
        mh, mw = adj["taps"]
        if a.shape[2:] != (mh, mw):
            a = F.pad(a, (0, mw - a.shape[3], 0, mh - a.shape[2]))
        parts.append(a)
    return torch.cat(parts, 1).contiguous()


class _Rollout(torch.autograd.Function):
    @staticmethod
    def forward(ctx, meta, *tensors):  # noqa: C901 - one loop, kept flat for speed
        plan, steps, vision_ext, motor_ext, rec, cl, beta = meta
        tf_v, tf_m = beta > 0 and not vision_ext, beta > 0 and not motor_ext  # teacher forcing
        nw = len(WEIGHT_NAMES)
        W = dict(zip(WEIGHT_NAMES, tensors[:nw]))
        uf0, um0, us0, up0, wf0, wm0, ws0, wp0, x_ext, p_ext = tensors[nw:]
        T = steps
        B = uf0.shape[0]
        dev = plan.on(uf0)
        mask = dev.get("mask")
        ref = uf0
        c_f, c_m, c_s = plan.c
        cfb, n_p = plan.cfb, plan.n_p
        n_f, n_m, n_ps = plan.units
        al_f, al_m, al_s = plan.alpha_v
        al_p = dev["al_p"]
        # canonical histories (slot 0: the initial state), time-major
        WF = _cl(ref, T + 1, B, cfb, *plan.bf, cl=cl)
        WM = _cl(ref, T + 1, B, c_m, *plan.sz_m, cl=cl)
        WS = _cl(ref, T + 1, B, c_s, *plan.sz_s, cl=cl)
        WP = ref.new_empty(T + 1, B, n_p + plan.n_in)  # [w_P^{t-1}, P^t] at slot t
        X = _cl(ref, T + 1, B, plan.fx**2, *plan.bx, cl=cl)  # X[t]: input of step t, X[t+1]: its prediction
        ML = ref.new_empty(T, B, plan.joints, plan.softmax)  # motor log predictions
        UF = _cl(ref, T if rec[0] else 1, B, cfb, *plan.bf, cl=cl)
        UM = _cl(ref, T if rec[1] else 1, B, c_m, *plan.sz_m, cl=cl)
        US = _cl(ref, T if rec[2] else 1, B, c_s, *plan.sz_s, cl=cl)
        UP = ref.new_empty(T if rec[3] else 1, B, n_p)
        chans = [cfb, c_m]
        ZF = _fused_buffer(ref, B, chans, plan.g_f.buf_size, plan.reg_f, cl=cl)  # inputs of the fused convs
        ZM = _fused_buffer(ref, B, chans, plan.g_m.buf_size, plan.reg_m, cl=cl)
        fill_f = _filler(ZF, chans, plan.reg_f, (plan.bf, plan.sz_m))
        fill_m = _filler(ZM, chans, plan.reg_m, (plan.bf, plan.sz_m))
        WF[0] = wf0
        WM[0] = wm0
        WS[0] = ws0
        WP[0, :, :n_p] = wp0
        if motor_ext:
            WP[:T, :, n_p:] = p_ext[:T]
            WP[T, :, n_p:] = 0.0
        else:
            WP[0, :, n_p:] = p_ext[0]
        X[0] = 0.0 if vision_ext else x_ext[0]
        W_f, b_f, W_m, b_m = W["W_f"], W["b_f"], W["W_m"], W["b_m"]
        W_in, W_out, b_out = W["W_in"], W["W_out"], W["b_out"]
        W_s, W_ms, W_sm = W["W_s"], W["W_ms"], W["W_sm"]
        K_p2v, K_v2p, W_p, b_p = W["K_p2v"], W["K_v2p"], W["W_p"], W["b_p"]
        W_moT, b_mo = W["W_mo"].t(), W["b_mo"]
        W_pT = W_p.t()
        b_lat = W["b_s"].repeat_interleave(plan.sz_s[0] * plan.sz_s[1])
        conv_in = _conv_fn(W_in * (1.0 - beta) if tf_v else W_in, plan.pad_in)
        conv_out = _conv_fn(W_out, plan.pad_out, b_out)
        conv_s = _conv_fn(W_s, plan.pad_s)
        native = not cl and ref.device.type == "cpu"  # small batches on CPU: the native kernel
        smT = _convT_fn(W_sm, plan.s[2], plan.op_sm, native=native)
        ms = _strided_conv_fn(W_ms, plan.s[2], native=native)
        xin_all = None  # the external frames' part of every step's V_F drive, one batched conv
        if vision_ext or tf_v:
            conv_ext = conv_in if vision_ext else _conv_fn(W_in * beta, plan.pad_in)
            xin_all = conv_ext(x_ext[:T].flatten(0, 1)).unflatten(0, (T, B)).unbind(0)
        WFt, WMt, WSt, WPt, Xt, MLt = (x.unbind(0) for x in (WF, WM, WS, WP, X, ML))
        UFt, UMt, USt, UPt = (x.unbind(0) if r else [x[0]] * T for x, r in zip((UF, UM, US, UP), rec))
        wp_state = [x[:, :n_p] for x in WPt]
        wp_in = [x[:, n_p:].view(B, plan.joints, plan.softmax) for x in WPt]
        sl_ps, sl_s = slice(n_f + n_m, n_p), slice(n_f + n_m, None)
        uf, um, us, up = uf0, um0, us0, up0
        for t in range(T):
            wf, wm, ws, wpx = WFt[t], WMt[t], WSt[t], WPt[t]
            fill_f((wf, wm))
            fill_m((wf, wm))
            # V_F
            cf = F.conv2d(ZF, W_f, b_f)
            if not vision_ext:
                cf += conv_in(Xt[t])  # the fed-back prediction (scaled by 1 - β)
            if xin_all is not None:
                cf += xin_all[t]
            uf = torch.add(cf, uf, alpha=al_f, out=UFt[t])
            if mask is not None:
                uf.mul_(mask)
            # V_M
            cm = F.conv2d(ZM, W_m, b_m)
            cm += smT(ws)
            um = torch.add(cm, um, alpha=al_m, out=UMt[t])
            # V_S (+ lateral from P_S at t-1)
            cs = torch.addmm(b_lat, wpx[:, sl_ps], K_p2v).view(B, c_s, *plan.sz_s)
            cs += conv_s(ws)
            cs += ms(wm)
            us = torch.add(cs, us, alpha=al_s, out=USt[t])
            wf_new = _act(uf, WFt[t + 1])
            _act(um, WMt[t + 1])
            ws_new = _act(us, WSt[t + 1])
            # V_O
            _act(conv_out(wf_new), Xt[t + 1])
            # proprioception (+ lateral from V_S at t)
            cp = torch.addmm(b_p, wpx, W_pT)
            cp[:, sl_s].addmm_(ws_new.reshape(B, -1), K_v2p)
            up = torch.addcmul(cp, al_p, up, out=UPt[t])
            wp_new = _act(up, wp_state[t + 1])
            logits = torch.addmm(b_mo, wp_new[:, :n_f], W_moT).view(B, plan.joints, plan.softmax)
            ml = torch.log_softmax(logits, -1, out=MLt[t])
            if not motor_ext:
                p_next = torch.exp(ml, out=wp_in[t + 1])
                if tf_m and t + 1 < T:
                    p_next.mul_(1.0 - beta).add_(p_ext[t + 1].view_as(p_next), alpha=beta)
        ctx.meta = meta
        ctx.set_materialize_grads(False)
        ctx.save_for_backward(*tensors[:nw], x_ext, p_ext, WF, WM, WS, WP, X, ML)
        return _to_image(X[1:], plan.fx, plan.image), ML, WF, WM, WS, WP, UF, UM, US, UP

    @staticmethod
    def backward(ctx, gX, gML, gWF, gWM, gWS, gWP, gUF, gUM, gUS, gUP):  # noqa: C901
        # The loop carries q = 2 dL/d(drive) of each layer (tanh(ũ/2)' = (1 - w²)/2), so that a
        # layer's update is one tanh_backward and one add; the adjoint kernels carry the 1/2.
        plan, steps, vision_ext, motor_ext, rec, cl, beta = ctx.meta
        tf_v, tf_m = beta > 0 and not vision_ext, beta > 0 and not motor_ext
        nw = len(WEIGHT_NAMES)
        saved = ctx.saved_tensors
        W = dict(zip(WEIGHT_NAMES, saved[:nw]))
        x_ext, p_ext, WF, WM, WS, WP, X, ML = saved[nw:]
        need = dict(zip(WEIGHT_NAMES, ctx.needs_input_grad[1 : 1 + nw]))
        n_state = ctx.needs_input_grad[1 + nw : 1 + nw + 8]
        need_x, need_p = ctx.needs_input_grad[1 + nw + 8 : 1 + nw + 10]
        wgrad = any(need.values())
        T = steps
        B = WF.shape[1]
        dev = plan.on(WF)
        mask = dev.get("mask")
        c_f, c_m, c_s = plan.c
        cfb, n_p = plan.cfb, plan.n_p
        n_f, n_m, n_ps = plan.units
        al_f, al_m, al_s = plan.alpha_v
        al_p = dev["al_p"]
        s2 = plan.s[2]
        gX = _from_image(gX, plan.fx, X[1:]) if gX is not None else None
        # adjoint kernels (with the 1/2 of q)
        A_f = _adjoint_weight(plan, plan.adj_f, W).mul_(0.5)
        A_m = _adjoint_weight(plan, plan.adj_m, W).mul_(0.5)
        W_in, W_out = W["W_in"], W["W_out"]
        adj_out = _conv_fn(_flipT(W_out).mul_(0.5), plan.apad_out)
        adj_in = (
            _convT_fn(W_in * 0.5, 1, (0, 0), native=False)
            if plan.pad_in == (0, 0, 0, 0)
            else _conv_fn(_flipT(W_in).mul_(0.5), plan.apad_in)
        )
        adj_s = _conv_fn(_flipT(W["W_s"]).mul_(0.5), plan.apad_s)
        native = not cl and WF.device.type == "cpu"
        adj_ms = _convT_fn(W["W_ms"] * 0.5, s2, plan.op_ms, native=native)
        adj_sm = _strided_conv_fn(W["W_sm"] * 0.5, s2, native=native)
        K_p2vT, K_v2pT = W["K_p2v"].t() * 0.5, W["K_v2p"].t() * 0.5
        W_p_h, W_mo = W["W_p"] * 0.5, W["W_mo"]
        chans = [cfb, c_m]
        YF = _fused_buffer(WF, B, chans, plan.adj_f["buf"], plan.adj_f["regions"], cl=cl)
        YM = _fused_buffer(WF, B, chans, plan.adj_m["buf"], plan.adj_m["regions"], cl=cl)
        fill_yf = _filler(YF, chans, plan.adj_f["regions"], (plan.bf, plan.sz_m))
        fill_ym = _filler(YM, chans, plan.adj_m["regions"], (plan.bf, plan.sz_m))
        # per-step q kept for the weight gradients / input gradients, else two rolling slots
        keep_f = wgrad or ((vision_ext or tf_v) and need_x)
        keep_p = wgrad or (motor_ext and need_p)
        GF = _cl(WF, T if keep_f else 2, B, cfb, *plan.bf, cl=cl)
        GM = _cl(WF, T if wgrad else 2, B, c_m, *plan.sz_m, cl=cl)
        GS = _cl(WF, T if wgrad else 2, B, c_s, *plan.sz_s, cl=cl)
        GP = WF.new_empty(T if keep_p else 2, B, n_p)
        GX = _cl(WF, T, B, *X.shape[2:], zero=True, cl=cl) if wgrad else None
        GL = WF.new_zeros(T, B, plan.n_in) if wgrad else None
        slot = (lambda t: t) if wgrad else (lambda t: t % 2)
        slot_f = (lambda t: t) if keep_f else (lambda t: t % 2)
        slot_p = (lambda t: t) if keep_p else (lambda t: t % 2)
        WFt, WMt, WSt, WPt, Xt, MLt = (x.unbind(0) for x in (WF, WM, WS, WP, X, ML))
        gUFt, gUMt, gUSt, gUPt = (
            (None if g is None else (g.unbind(0) if r else [None] * (T - 1) + [g[0]]))
            for g, r in zip((gUF, gUM, gUS, gUP), rec)
        )
        sl_s = slice(n_f + n_m, None)
        gwf = _cl(WF, B, cfb, *plan.bf, zero=True, cl=cl)
        gwm = _cl(WF, B, c_m, *plan.sz_m, zero=True, cl=cl)
        gws = _cl(WF, B, c_s, *plan.sz_s, zero=True, cl=cl)
        gwp = WF.new_zeros(B, n_p)
        qf = qm = qs = qp = None  # q of step t+1
        g_x_next = g_p_next = None
        g_x0 = g_p0 = None
        gp_ext = torch.zeros_like(p_ext) if need_p else None
        for t in range(T - 1, -1, -1):
            # upstream gradients of state^t (slot t+1)
            if gWF is not None:
                gwf += gWF[t + 1]
            if gWM is not None:
                gwm += gWM[t + 1]
            if gWS is not None:
                gws += gWS[t + 1]
            if gWP is not None:
                gwp += gWP[t + 1, :, :n_p]
            # motor head
            ml = MLt[t]
            gml = gML[t] if gML is not None else None
            if g_p_next is not None:
                extra = g_p_next.view(B, plan.joints, plan.softmax) * ml.exp()
                gml = extra if gml is None else gml.add(extra)
            if gml is not None:
                gl = torch._log_softmax_backward_data(gml, ml, -1, ml.dtype).view(B, plan.n_in)
                if GL is not None:
                    GL[t] = gl
                gwp[:, :n_f].addmm_(gl, W_mo)
            # proprioceptive leak
            tb = _tanh_bwd(gwp, WPt[t + 1][:, :n_p])
            qp = tb if qp is None else torch.addcmul(tb, al_p, qp, out=GP[slot_p(t)])
            if gUPt is not None and gUPt[t] is not None:
                qp = qp.add(gUPt[t], alpha=2.0)
            gin = qp @ W_p_h  # (B, N + n_in)
            gwp = gin[:, :n_p].contiguous()
            g_p_t = gin[:, n_p:]
            if GP is not None and keep_p and qp.data_ptr() != GP[t].data_ptr():
                GP[t] = qp
            gws.add_(torch.mm(qp[:, sl_s], K_v2pT).view(B, c_s, *plan.sz_s))
            # vision head
            gx = gX[t] if gX is not None else None
            if g_x_next is not None:
                gx = g_x_next if gx is None else gx.add(g_x_next)
            if gx is not None:
                qpre = _tanh_bwd(gx, Xt[t + 1])  # twice the gradient of 2 pre
                if GX is not None:
                    GX[t] = qpre
                gwf += adj_out(qpre)
            # visual leaks
            qf = _leak_bwd(gwf, WFt[t + 1], qf, al_f, GF[slot_f(t)])
            if gUFt is not None and gUFt[t] is not None:
                qf.add_(gUFt[t], alpha=2.0)
            if mask is not None:
                qf.mul_(mask)
            qm = _leak_bwd(gwm, WMt[t + 1], qm, al_m, GM[slot(t)])
            if gUMt is not None and gUMt[t] is not None:
                qm.add_(gUMt[t], alpha=2.0)
            qs = _leak_bwd(gws, WSt[t + 1], qs, al_s, GS[slot(t)])
            if gUSt is not None and gUSt[t] is not None:
                qs.add_(gUSt[t], alpha=2.0)
            # adjoints: gradients of state^{t-1}
            fill_yf((qf, qm))
            fill_ym((qf, qm))
            gwf = F.conv2d(YF, A_f)
            gwm = F.conv2d(YM, A_m)
            gwm += adj_ms(qs)
            gws = adj_s(qs)
            gws += adj_sm(qm)
            gwp[:, sl_s] += torch.mm(qs.reshape(B, -1), K_p2vT)
            # inputs of step t
            if not vision_ext and (t > 0 or need_x):
                gxt = adj_in(qf)
                if t > 0:
                    g_x_next = gxt.mul_(1.0 - beta) if tf_v else gxt
                else:
                    g_x0 = gxt
            if not motor_ext:
                if t > 0:
                    g_p_next = g_p_t * (1.0 - beta) if tf_m else g_p_t
                    if tf_m and need_p:
                        gp_ext[t] = g_p_t * beta
                else:
                    g_p0 = g_p_t
        # initial states: ũ^{-1} enters step 0 with weight α
        grads_state = [qf * (0.5 * al_f), qm * (0.5 * al_m), qs * (0.5 * al_s), qp * (0.5 * al_p), gwf, gwm, gws, gwp]
        grads_state = [g if n else None for g, n in zip(grads_state, n_state)]
        # inputs
        gx_ext = None
        if need_x:
            gx_ext = torch.zeros_like(x_ext)
            if vision_ext:
                gx_ext[:T] = adj_in(GF.flatten(0, 1)).unflatten(0, (T, B))
            else:
                if tf_v and T > 1:  # x_ext^t enters step t with weight β
                    gx_ext[1:T] = adj_in(GF[1:T].flatten(0, 1)).unflatten(0, (T - 1, B)).mul_(beta)
                gx_ext[0] = g_x0
        if need_p:
            if motor_ext:
                gp_ext[:T] = (GP.flatten(0, 1) @ W_p_h[:, n_p:]).unflatten(0, (T, B))
            else:
                gp_ext[0] = g_p0
        gw = dict.fromkeys(WEIGHT_NAMES)
        if wgrad:
            x_in = x_ext[:T] if vision_ext else X[:T]  # what entered the V_F drive at each step
            if tf_v:
                x_in = torch.add(X[:T] * (1.0 - beta), x_ext[:T], alpha=beta)
            gw = _weight_grads(plan, W, need, T, x_in, WF, WM, WS, WP, X, GF, GM, GS, GP, GX, GL)
        return (None, *[gw[n] for n in WEIGHT_NAMES], *grads_state, gx_ext, gp_ext)


def _wconv(
    gout: Tensor, inp: Tensor, wshape, stride: int = 1, padding=(0, 0), transposed: bool = False, output_padding=(0, 0)
) -> Tensor:
    """Gradient of a (transposed) convolution's weight, one op over the whole batch."""
    w = inp.new_empty(wshape)
    return _conv_bwd(
        gout,
        inp,
        w,
        None,
        [stride, stride],
        list(padding),
        [1, 1],
        transposed,
        list(output_padding),
        1,
        [False, True, False],
    )[1]


def _src_wgrad(gout: Tensor, src: Tensor, omin: tuple[int, int], taps: tuple[int, int]) -> Tensor:
    """gW[o, i, m] = Σ_I gout[o, I] src[i, I + omin + m] (zero outside src), m < taps.

    Uses the symmetric ``padding`` of the convolution and a larger kernel where the source
    sits asymmetrically, so that no padded copy of the (large) history is made.
    """
    pads, ks, offs = [], [], []
    for d in range(2):
        hs, ho = src.shape[2 + d], gout.shape[2 + d]
        top = -omin[d]
        bottom = ho + taps[d] - 1 - hs - top
        p = max(top, bottom, 0)
        pads.append(p)
        ks.append(hs + 2 * p - ho + 1)
        offs.append(omin[d] + p)
    g = _wconv(gout, src, (gout.shape[1], src.shape[1], ks[0], ks[1]), padding=pads)
    if (ks[0], ks[1]) != taps:
        g = g[:, :, offs[0] : offs[0] + taps[0], offs[1] : offs[1] + taps[1]]
    return g


def _weight_grads(plan, W, need, T, x_in, WF, WM, WS, WP, X, GF, GM, GS, GP, GX, GL) -> dict[str, Tensor | None]:
    """Gradients of the derived weights: each one batched op over all T·B steps."""
    gw = dict.fromkeys(WEIGHT_NAMES)
    n_f, n_m, n_ps = plan.units
    n_p = plan.n_p
    s2 = plan.s[2]
    gf2, gm2, gs2 = GF.flatten(0, 1), GM.flatten(0, 1), GS.flatten(0, 1)
    wf_in, wm_in = WF[:T].flatten(0, 1), WM[:T].flatten(0, 1)
    if need["W_f"]:
        gw["W_f"] = torch.cat(
            [_src_wgrad(gf2, src, s.omin, plan.g_f.taps) for src, s in zip((wf_in, wm_in), plan.g_f.sources)], 1
        )
    if need["b_f"]:
        gw["b_f"] = gf2.sum((0, 2, 3))
    if need["W_m"]:
        gw["W_m"] = torch.cat(
            [_src_wgrad(gm2, src, s.omin, plan.g_m.taps) for src, s in zip((wf_in, wm_in), plan.g_m.sources)], 1
        )
    if need["b_m"]:
        gw["b_m"] = gm2.sum((0, 2, 3))
    if need["W_in"]:
        xs = x_in.flatten(0, 1)
        gw["W_in"] = _src_wgrad(gf2, xs, plan.g_in.sources[0].omin, plan.g_in.taps)
    gx2 = GX.flatten(0, 1)
    if need["W_out"]:
        gw["W_out"] = _src_wgrad(gx2, WF[1:].flatten(0, 1), plan.g_out.sources[0].omin, plan.g_out.taps)
    if need["b_out"]:
        gw["b_out"] = gx2.sum((0, 2, 3))
    if need["W_s"]:
        gw["W_s"] = _src_wgrad(gs2, WS[:T].flatten(0, 1), plan.g_s.sources[0].omin, plan.g_s.taps)
    if need["b_s"]:
        gw["b_s"] = gs2.sum((0, 2, 3))
    if need["W_ms"]:
        gw["W_ms"] = _wconv(gs2, wm_in, W["W_ms"].shape, stride=s2)
    if need["W_sm"]:
        gw["W_sm"] = _wconv(
            gm2, WS[:T].flatten(0, 1), W["W_sm"].shape, stride=s2, transposed=True, output_padding=plan.op_sm
        )
    if need["K_p2v"]:
        gw["K_p2v"] = WP[:T, :, n_f + n_m : n_p].flatten(0, 1).t() @ gs2.flatten(1)
    gp2 = GP.flatten(0, 1)
    if need["K_v2p"]:
        gw["K_v2p"] = WS[1:].flatten(0, 1).flatten(1).t() @ gp2[:, n_f + n_m :]
    if need["W_p"]:
        gw["W_p"] = gp2.t() @ WP[:T].flatten(0, 1)
    if need["b_p"]:
        gw["b_p"] = gp2.sum(0)
    gl2 = GL.flatten(0, 1)
    if need["W_mo"]:
        gw["W_mo"] = gl2.t() @ WP[1:, :, :n_f].flatten(0, 1)
    if need["b_mo"]:
        gw["b_mo"] = gl2.sum(0)
    for n in WEIGHT_NAMES:  # the G's hold q = twice the drive gradients (all but the motor head's)
        if gw[n] is not None and n not in ("W_mo", "b_mo"):
            gw[n] = gw[n].mul_(0.5)
    return gw


# ---------------------------------------------------------------------------- entry point
def fast_rollout(
    net,
    state: State,
    steps: int,
    vision_ext: bool,
    motor_ext: bool,
    vision: Tensor,
    motor: Tensor,
    record: tuple[str, ...],
    teacher_forcing: float = 0.0,
) -> Rollout:
    """Drop-in for the reference loop of :meth:`PVMDNN.rollout` (same arguments, same result)."""
    keep_freed_memory()  # once per process: the large buffers below are reused, not page-faulted anew
    plan = _plan(net)
    T = int(steps)
    Wd = derived_weights(net, plan)
    B = state.batch_size
    u, v = state.u, state.v
    f, fx = plan.f, plan.fx
    uf0 = _blocked(u["VF"], f, plan.bf) * G
    wf0 = _blocked(v["VF"], f, plan.bf) * (1.0 / A)
    um0, wm0 = u["VM"] * G, v["VM"] * (1.0 / A)
    us0, ws0 = u["VS"] * G, v["VS"] * (1.0 / A)
    up0 = torch.cat([u[k] for k in PROPRIO_LAYERS], 1) * G
    wp0 = torch.cat([v[k] for k in PROPRIO_LAYERS], 1) * (1.0 / A)
    beta = float(teacher_forcing)
    tv = T if vision_ext or beta > 0 else 1
    tm = T if motor_ext or beta > 0 else 1
    x_ext = _blocked(vision[:, :tv].transpose(0, 1).reshape(tv * B, 1, *plan.image), fx, plan.bx)
    cl = B >= CHANNELS_LAST_MIN_BATCH
    x_ext = x_ext.contiguous(memory_format=torch.channels_last if cl else torch.contiguous_format)
    x_ext = x_ext.unflatten(0, (tv, B))
    p_ext = motor[:, :tm].transpose(0, 1).reshape(tm, B, plan.n_in)
    rec = tuple(any(k in record for k in group) for group in (("VF",), ("VM",), ("VS",), PROPRIO_LAYERS))
    meta = (plan, T, bool(vision_ext), bool(motor_ext), rec, cl, beta)
    vis_out, ML, WF, WM, WS, WP, UF, UM, US, UP = _Rollout.apply(
        meta, *[Wd[n] for n in WEIGHT_NAMES], uf0, um0, us0, up0, wf0, wm0, ws0, wp0, x_ext, p_ext
    )
    # back to the reference layout, (B, T, ...)
    motor_log = ML.transpose(0, 1)

    def vf(x: Tensor) -> Tensor:  # (n, B, C f², Hb, Wb) -> (n, B, C, H, W)
        n = x.shape[0]
        return _unblocked(x.flatten(0, 1), f, plan.sz_f).unflatten(0, (n, B))

    n_f, n_m, n_ps = plan.units
    sl_p = {"PF": slice(0, n_f), "PM": slice(n_f, n_f + n_m), "PS": slice(n_f + n_m, n_f + n_m + n_ps)}

    def acts(k: str, sl: slice) -> Tensor:
        if k == "VF":
            return vf(WF[sl]) * A
        if k == "VM":
            return WM[sl] * A
        if k == "VS":
            return WS[sl] * A
        return WP[sl, :, sl_p[k]] * A

    def ints(k: str, sl: slice) -> Tensor:
        if k == "VF":
            return vf(UF[sl]) * (1.0 / G)
        if k == "VM":
            return UM[sl] * (1.0 / G)
        if k == "VS":
            return US[sl] * (1.0 / G)
        return UP[sl, :, sl_p[k]] * (1.0 / G)

    activations = {k: acts(k, slice(1, T + 1)).transpose(0, 1) for k in record}
    internal = {k: ints(k, slice(0, T)).transpose(0, 1) for k in record}
    final = State({k: ints(k, slice(-1, None))[0] for k in LAYERS}, {k: acts(k, slice(T, T + 1))[0] for k in LAYERS})
    return Rollout(
        vision=vis_out,
        motor=motor_log.exp(),
        motor_log=motor_log,
        activations=activations,
        internal=internal,
        final=final,
    )

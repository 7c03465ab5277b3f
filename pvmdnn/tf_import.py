"""The authors' TensorFlow 1 release, read into this project's network: its ``settings.ini`` and its checkpoint.

:func:`read_settings` reads the release's ``settings.ini`` into the project's pathway configs, and
:func:`map_release_tensors` maps the tensors of a checkpoint written by the release's ``train.py`` (read by
:mod:`pvmdnn.tf_checkpoint`) onto the parameters and learned initial states of :class:`~pvmdnn.network.PVMDNN`:

============================================  ==============================================================
release tensor (TF layout)                     project parameter (PyTorch layout)
============================================  ==============================================================
``v1/CONV_VALID/Matrix`` (k, k, 1, C_F) HWIO   ``visual.k_in`` (C_F, 1, k, k) OIHW; ``.../Bias`` ``visual.b_f``
``v1/ConvTranspose/Matrix`` (k, k, C_F, C_M)   ``visual.k_mf`` (C_M, C_F, k, k) (in, out, h, w)
``v1/RC/Matrix`` (2, 2, C_F, C_F)              ``visual.k_rec_f``; likewise ``v2/*``, ``v3/*`` for V_M, V_S
``v3/ConvTranspose/Matrix`` (9, 13, C_S, N_S)  ``k_p2v`` (P_S -> V_S lateral)
``p3/CONV_VALID/Matrix`` (9, 13, C_S, N_S)     ``k_v2p`` (V_S -> P_S lateral); ``.../Bias`` ``proprio.b_s``
``p3/MOTOR/Matrix``, ``p3/RC/Matrix``          ``proprio.w_ms``, ``proprio.w_ss`` (1x1 convolutions)
``p1/Linear/Matrix`` ([P, y_M, y_F], N_F)      ``proprio.w_in``, ``w_mf``, ``w_ff`` (rows split, transposed)
``p2/Linear/Matrix`` ([y_F, y_S, y_M], N_M)    ``proprio.w_fm``, ``w_sm``, ``w_mm``
``w_prop_out``, ``b_prop_out``                 ``proprio.w_out``, ``proprio.b_out``
``Conv/Matrix`` (5, 5, C_F, 1), ``Conv/Bias``  ``visual.k_out`` (flipped: see below), ``visual.b_out``
``init_v1_h`` ... ``init_p3_h`` (NHWC)         ``initial_states.VF`` ... ``PS`` (NCHW)
============================================  ==============================================================

The release computes V_O as a k x k 'same' convolution of V_F zero-padded by (k-1)/2 on each side, which is
a full convolution: the transposed convolution of Eq. (1) with the kernel flipped in both axes (it needs an
odd k and stride 1, checked). ``Adam`` slots, ``beta*_power`` and the unused ``w_vision_out`` /
``b_vision_out`` are reported as ignored. Every shape is checked against what ``settings.ini`` and the
training file say, and a mismatch raises :class:`ReleaseImportError` naming the tensor or the key.
"""

from __future__ import annotations

import configparser
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from pvmdnn.config import ProprioceptivePathwayConfig, VisualPathwayConfig

RELEASE_LAYERS = {"VF": "v1", "VM": "v2", "VS": "v3", "PF": "p1", "PM": "p2", "PS": "p3"}
UNUSED_TENSORS = ("w_vision_out", "b_vision_out")


class ReleaseImportError(ValueError):
    """settings.ini, the checkpoint and the training file disagree, or one of them lacks what is needed."""


@dataclass
class ReleaseSettings:
    """What the release's ``settings.ini`` says, in this project's terms.

    Attributes:
        visual, proprio: The pathway configs (units, τ, kernels, strides; recurrent kernel 2).
        map_sizes: (h, w) of V_F, V_M, V_S (``v*_msize_h``, ``v*_msize_w``).
        num_sequences: ``originalNumberOfPrimitives``: rows of each learned initial state.
        ers: The release's ERS: ``window`` (``windowLength``), ``iterations`` (``numIterations``), ``lr``
            (``lrate``: the ERS optimiser is built with the training learning rate), ``loss_type``
            (``lossType``: 1 vision, 2 proprioception, 3 both).
        train_file: ``data_fn``, the file the network was trained on.
        path: The file read.
    """

    visual: VisualPathwayConfig
    proprio: ProprioceptivePathwayConfig
    map_sizes: dict[str, tuple[int, int]]
    num_sequences: int
    ers: dict[str, float | int]
    train_file: str
    path: Path = field(default_factory=Path)


def _settings_value(cfg: configparser.ConfigParser, path: Path, section: str, key: str, kind: type):
    if not cfg.has_option(section, key):
        raise ReleaseImportError(f"{path}: [{section}] {key} is missing")
    raw = cfg.get(section, key)
    try:
        if kind is bool:
            return raw.strip().lower() in ("1", "true", "yes")
        return kind(float(raw)) if kind is int else kind(raw)
    except ValueError:
        raise ReleaseImportError(f"{path}: [{section}] {key} = {raw!r} is not a {kind.__name__}") from None


def read_settings(path: str | Path) -> ReleaseSettings:
    """The release's ``settings.ini``, checked for what this project's network can carry.

    The project's network has lateral connections between the slow layers only, square kernels, equal strides
    in both axes and P_S as plain neurons: a settings file outside that raises :class:`ReleaseImportError`
    naming the key.
    """
    path = Path(path)
    if not path.is_file():
        raise ReleaseImportError(f"{path}: no such settings file")
    cfg = configparser.ConfigParser(inline_comment_prefixes=("#",))
    cfg.optionxform = str  # keys are case-sensitive (v1_convFilter_h)
    try:
        cfg.read(path)
    except configparser.Error as e:
        raise ReleaseImportError(f"{path}: not a settings.ini ({type(e).__name__})") from None
    net, test = "networkSettings", "forTesting"

    def get(key: str, kind: type = int, section: str = net):
        return _settings_value(cfg, path, section, key, kind)

    for high in ("enableLateral_high_visionToProp", "enableLateral_high_propToVision"):
        if not get(high, bool):
            raise ReleaseImportError(f"{path}: [{net}] {high} = 0: the network here always has the slow lateral links")
    for level in ("mid", "low"):
        for way in ("visionToProp", "propToVision"):
            key = f"enableLateral_{level}_{way}"
            if get(key, bool):
                raise ReleaseImportError(
                    f"{path}: [{net}] {key} = 1: the network here has lateral links between the slow layers only"
                )
    kernels, strides, sizes = [], [], {}
    for layer, name in (("VF", "v1"), ("VM", "v2"), ("VS", "v3")):
        kh, kw = get(f"{name}_convFilter_h"), get(f"{name}_convFilter_w")
        sh, sw = get(f"{name}_convStride_h"), get(f"{name}_convStride_w")
        if kh != kw:
            raise ReleaseImportError(f"{path}: [{net}] {name}_convFilter_h = {kh} != {name}_convFilter_w = {kw}")
        if sh != sw:
            raise ReleaseImportError(f"{path}: [{net}] {name}_convStride_h = {sh} != {name}_convStride_w = {sw}")
        kernels.append(kh)
        strides.append(sh)
        sizes[layer] = (get(f"{name}_msize_h"), get(f"{name}_msize_w"))
    if strides[0] != 1 or kernels[0] % 2 == 0:
        raise ReleaseImportError(
            f"{path}: [{net}] v1_convFilter {kernels[0]}, v1_convStride {strides[0]}: the release's 'same' output "
            "convolution equals the transposed convolution here only for an odd kernel at stride 1"
        )
    if (get("p3_msize_h"), get("p3_msize_w")) != (1, 1):
        raise ReleaseImportError(f"{path}: [{net}] p3_msize must be 1 x 1 (P_S as neurons)")
    if (get("p3_convFilter_h"), get("p3_convFilter_w")) != sizes["VS"]:
        raise ReleaseImportError(
            f"{path}: [{net}] p3_convFilter {get('p3_convFilter_h')} x {get('p3_convFilter_w')} must equal "
            f"v3_msize {sizes['VS'][0]} x {sizes['VS'][1]} (the V_S -> P_S lateral reads the whole map)"
        )
    visual = VisualPathwayConfig(
        channels=tuple(get(f"v{i}_unit") for i in (1, 2, 3)),
        tau=tuple(get(f"v{i}_tau", float) for i in (1, 2, 3)),
        kernels=tuple(kernels),
        strides=tuple(strides),
        recurrent_kernel=2,
    )
    proprio = ProprioceptivePathwayConfig(
        units=tuple(get(f"p{i}_unit") for i in (1, 2, 3)),
        tau=tuple(get(f"p{i}_tau", float) for i in (1, 2, 3)),
    )
    ers = {
        "window": get("windowLength", int, test),
        "iterations": get("numIterations", int, test),
        "lr": get("lrate", float, "learningParameters"),
        "loss_type": get("lossType", int, test),
    }
    return ReleaseSettings(
        visual=visual,
        proprio=proprio,
        map_sizes=sizes,
        num_sequences=get("originalNumberOfPrimitives", int, test),
        ers=ers,
        train_file=cfg.get("generalSettings", "data_fn", fallback=""),
        path=path,
    )


def check_image_size(settings: ReleaseSettings, image_size: tuple[int, int], train_path: str | Path) -> None:
    """settings.ini's map sizes must follow from the training file's frames by the kernels and strides."""
    h, w = image_size
    for layer, name, k, s in zip(
        ("VF", "VM", "VS"), ("v1", "v2", "v3"), settings.visual.kernels, settings.visual.strides, strict=True
    ):
        h, w = (h - k) // s + 1, (w - k) // s + 1
        if settings.map_sizes[layer] != (h, w):
            got = settings.map_sizes[layer]
            raise ReleaseImportError(
                f"{settings.path}: [networkSettings] {name}_msize {got[0]} x {got[1]} disagrees with {train_path}: "
                f"its {image_size[0]} x {image_size[1]} frames give {h} x {w}"
            )


def release_tensor_shapes(
    settings: ReleaseSettings, num_joints: int, softmax_units: int
) -> dict[str, tuple[tuple[int, ...], str]]:
    """Every tensor the release's model reads: name -> (shape in TF layout, the keys that decide it)."""
    (c_f, c_m, c_s), (k0, k1, k2) = settings.visual.channels, settings.visual.kernels
    n_f, n_m, n_s = settings.proprio.units
    hs, ws = settings.map_sizes["VS"]
    n, d = settings.num_sequences, num_joints * softmax_units
    nets = "settings.ini [networkSettings]"
    out = {
        "v1/CONV_VALID/Matrix": ((k0, k0, 1, c_f), f"{nets} v1_convFilter_*, v1_unit"),
        "v1/CONV_VALID/Bias": ((c_f,), f"{nets} v1_unit"),
        "v1/ConvTranspose/Matrix": ((k1, k1, c_f, c_m), f"{nets} v2_convFilter_*, v1_unit, v2_unit"),
        "v1/RC/Matrix": ((2, 2, c_f, c_f), f"{nets} v1_unit (2 x 2 recurrent kernel)"),
        "v2/CONV_VALID/Matrix": ((k1, k1, c_f, c_m), f"{nets} v2_convFilter_*, v1_unit, v2_unit"),
        "v2/CONV_VALID/Bias": ((c_m,), f"{nets} v2_unit"),
        "v2/ConvTranspose/Matrix": ((k2, k2, c_m, c_s), f"{nets} v3_convFilter_*, v2_unit, v3_unit"),
        "v2/RC/Matrix": ((2, 2, c_m, c_m), f"{nets} v2_unit (2 x 2 recurrent kernel)"),
        "v3/CONV_VALID/Matrix": ((k2, k2, c_m, c_s), f"{nets} v3_convFilter_*, v2_unit, v3_unit"),
        "v3/CONV_VALID/Bias": ((c_s,), f"{nets} v3_unit"),
        "v3/ConvTranspose/Matrix": ((hs, ws, c_s, n_s), f"{nets} v3_msize_*, v3_unit, p3_unit"),
        "v3/RC/Matrix": ((2, 2, c_s, c_s), f"{nets} v3_unit (2 x 2 recurrent kernel)"),
        "p1/Linear/Matrix": ((d + n_m + n_f, n_f), f"{nets} p1_unit, p2_unit; the training file's motor width {d}"),
        "p1/Linear/Bias": ((n_f,), f"{nets} p1_unit"),
        "p2/Linear/Matrix": ((n_f + n_s + n_m, n_m), f"{nets} p1_unit, p2_unit, p3_unit"),
        "p2/Linear/Bias": ((n_m,), f"{nets} p2_unit"),
        "p3/CONV_VALID/Matrix": ((hs, ws, c_s, n_s), f"{nets} p3_convFilter_*, v3_unit, p3_unit"),
        "p3/CONV_VALID/Bias": ((n_s,), f"{nets} p3_unit"),
        "p3/MOTOR/Matrix": ((1, 1, n_m, n_s), f"{nets} p2_unit, p3_unit"),
        "p3/RC/Matrix": ((1, 1, n_s, n_s), f"{nets} p3_unit"),
        "w_prop_out": ((n_f, d), f"{nets} p1_unit; the training file's motor width {d}"),
        "b_prop_out": ((d,), f"the training file's motor width {d}"),
        "Conv/Matrix": ((k0, k0, c_f, 1), f"{nets} v1_convFilter_*, v1_unit"),
        "Conv/Bias": ((1,), "one output channel"),
    }
    for layer, name in RELEASE_LAYERS.items():
        if layer == "PS":
            shape = (n, 1, 1, n_s)
        elif layer.startswith("P"):
            shape = (n, settings.proprio.units[("PF", "PM").index(layer)])
        else:
            i = ("VF", "VM", "VS").index(layer)
            shape = (n, *settings.map_sizes[layer], settings.visual.channels[i])
        out[f"init_{name}_h"] = (shape, f"settings.ini [forTesting] originalNumberOfPrimitives, {nets} {name}_*")
    return out


def is_ignored(name: str) -> bool:
    """Tensors of the checkpoint the model does not read: optimiser slots and the deprecated visual readout."""
    return "/Adam" in name or name.startswith("beta1_power") or name.startswith("beta2_power") or name in UNUSED_TENSORS


def check_release_tensors(
    shapes: dict[str, tuple[int, ...]], settings: ReleaseSettings, **sizes: int
) -> dict[str, tuple[int, ...]]:
    """Every tensor the model reads is present with the shape settings.ini and the training file imply.

    Returns:
        The tensors the model reads: name -> shape (TF layout).
    """
    wanted = release_tensor_shapes(settings, **sizes)
    for name, (expected, decided_by) in wanted.items():
        if name not in shapes:
            raise ReleaseImportError(f"checkpoint has no tensor {name!r} (expected shape {expected})")
        if tuple(shapes[name]) != expected:
            raise ReleaseImportError(
                f"tensor {name!r} has shape {tuple(shapes[name])}, but {decided_by} give {expected}"
            )
    return {name: shape for name, (shape, _) in wanted.items()}


def _hwio_to_oihw(x: np.ndarray) -> np.ndarray:
    return x.transpose(3, 2, 0, 1)


def map_release_tensors(tensors: dict[str, np.ndarray], settings: ReleaseSettings) -> dict[str, torch.Tensor]:
    """The project's state dict (``PVMDNN`` names) from the release's tensors (already checked).

    TF convolutions are HWIO and PyTorch's OIHW; TF's ``conv2d_transpose`` filter is (h, w, out, in) and
    PyTorch's ``conv_transpose2d`` weight (in, out, h, w): both convert by the same transpose (3, 2, 0, 1).
    The fully connected matrices are (in, out) and PyTorch's (out, in).
    """
    t = tensors
    n_f, n_m, n_s = settings.proprio.units
    d = t["w_prop_out"].shape[1]
    p1, p2 = t["p1/Linear/Matrix"], t["p2/Linear/Matrix"]
    k_out = _hwio_to_oihw(t["Conv/Matrix"]).transpose(1, 0, 2, 3)[:, :, ::-1, ::-1]  # (C_F, 1, k, k), flipped
    out = {
        "k_p2v": _hwio_to_oihw(t["v3/ConvTranspose/Matrix"]),  # (N_S, C_S, H_S, W_S)
        "k_v2p": _hwio_to_oihw(t["p3/CONV_VALID/Matrix"]),  # (N_S, C_S, H_S, W_S)
        "visual.k_in": _hwio_to_oihw(t["v1/CONV_VALID/Matrix"]),
        "visual.k_fm": _hwio_to_oihw(t["v2/CONV_VALID/Matrix"]),
        "visual.k_ms": _hwio_to_oihw(t["v3/CONV_VALID/Matrix"]),
        "visual.k_mf": _hwio_to_oihw(t["v1/ConvTranspose/Matrix"]),
        "visual.k_sm": _hwio_to_oihw(t["v2/ConvTranspose/Matrix"]),
        "visual.k_out": k_out,
        "visual.k_rec_f": _hwio_to_oihw(t["v1/RC/Matrix"]),
        "visual.k_rec_m": _hwio_to_oihw(t["v2/RC/Matrix"]),
        "visual.k_rec_s": _hwio_to_oihw(t["v3/RC/Matrix"]),
        "visual.b_f": t["v1/CONV_VALID/Bias"],
        "visual.b_m": t["v2/CONV_VALID/Bias"],
        "visual.b_s": t["v3/CONV_VALID/Bias"],
        "visual.b_out": t["Conv/Bias"],
        "proprio.w_in": p1[:d].T,  # rows: [P^t (D*S), y_M, y_F]
        "proprio.w_mf": p1[d : d + n_m].T,
        "proprio.w_ff": p1[d + n_m :].T,
        "proprio.b_f": t["p1/Linear/Bias"],
        "proprio.w_fm": p2[:n_f].T,  # rows: [y_F, y_S, y_M]
        "proprio.w_sm": p2[n_f : n_f + n_s].T,
        "proprio.w_mm": p2[n_f + n_s :].T,
        "proprio.b_m": t["p2/Linear/Bias"],
        "proprio.w_ms": t["p3/MOTOR/Matrix"][0, 0].T,
        "proprio.w_ss": t["p3/RC/Matrix"][0, 0].T,
        "proprio.b_s": t["p3/CONV_VALID/Bias"],
        "proprio.w_out": t["w_prop_out"].T,
        "proprio.b_out": t["b_prop_out"],
    }
    for layer, name in RELEASE_LAYERS.items():
        h = t[f"init_{name}_h"]
        if layer == "PS":
            h = h.reshape(h.shape[0], -1)  # (N, 1, 1, N_S) -> (N, N_S)
        elif layer.startswith("V"):
            h = h.transpose(0, 3, 1, 2)  # NHWC -> NCHW
        out[f"initial_states.{layer}"] = h
    return {k: torch.from_numpy(np.ascontiguousarray(v, dtype=np.float32)) for k, v in out.items()}

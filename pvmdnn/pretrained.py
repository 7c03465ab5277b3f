"""Trained networks in the box: weights-only safetensors files, checked by their SHA-256.

A pretrained network ``NAME`` is three files in ``pvmdnn/weights/`` (or beside a ``.safetensors`` path given
instead of a name):

* ``NAME.safetensors``: the LightningModule's state dict (weights and learned initial states; loading it runs
  no pickled code);
* ``NAME.yaml``: the run's LightningCLI config (data, model, trainer);
* ``NAME.json``: the file's SHA-256 and size, the module's hyper-parameters, where it came from and its scores.

:func:`materialize` checks the hash (a file that does not match is refused, naming both digests) and writes a
run folder (``config.yaml`` + ``checkpoints/best.ckpt``) that every command takes; ``--pretrained NAME`` of
``pvmdnn-test``, ``pvmdnn-ers``, ``pvmdnn-report`` and ``pvmdnn-imitate`` does that for you.
:func:`export` writes the three files from a trained run.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import torch
import yaml

from pvmdnn.atomic import atomic_open

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
CACHE_ENV = "PVMDNN_CACHE"  # where materialized run folders go (default: ~/.cache/pvmdnn)


class PretrainedError(ValueError):
    """A pretrained network that is unknown, incomplete or does not match its recorded hash."""


@dataclasses.dataclass(frozen=True)
class Pretrained:
    """One pretrained network's files and record."""

    name: str
    weights: Path
    config: Path
    record: dict[str, Any]

    @property
    def sha256(self) -> str:
        return self.record["sha256"]


def available() -> list[str]:
    """The names shipped in ``pvmdnn/weights/``."""
    return sorted(p.stem for p in WEIGHTS_DIR.glob("*.json")) if WEIGHTS_DIR.is_dir() else []


def find(name_or_path: str | os.PathLike) -> Pretrained:
    """The pretrained network called ``name_or_path`` (a shipped name, or a ``.safetensors`` path)."""
    text = str(name_or_path)
    weights = Path(text) if text.endswith(".safetensors") else WEIGHTS_DIR / f"{text}.safetensors"
    if not text.endswith(".safetensors") and text not in available():
        raise PretrainedError(f"--pretrained {text}: no such network (shipped: {', '.join(available()) or 'none'})")
    record_path, config = weights.with_suffix(".json"), weights.with_suffix(".yaml")
    for path in (weights, record_path, config):
        if not path.is_file():
            raise PretrainedError(
                f"--pretrained {text}: {path} is missing (a pretrained network is .safetensors, "
                ".json and .yaml side by side)"
            )
    try:
        record = json.loads(record_path.read_text())
    except json.JSONDecodeError as e:
        raise PretrainedError(f"{record_path}: not JSON ({e})") from None
    if not isinstance(record, dict) or "sha256" not in record or "hyper_parameters" not in record:
        raise PretrainedError(f"{record_path}: expected keys sha256 and hyper_parameters")
    return Pretrained(weights.stem, weights, config, record)


def file_sha256(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def load_state_dict(p: Pretrained) -> dict[str, torch.Tensor]:
    """The state dict of ``p`` after checking its SHA-256 against the record."""
    from safetensors.torch import load_file

    digest = file_sha256(p.weights)
    if digest != p.sha256:
        raise PretrainedError(
            f"{p.weights}: SHA-256 {digest} does not match the recorded {p.sha256} ({p.weights.with_suffix('.json')}): "
            "the file is corrupt or not this network's; restore it (git checkout) or export it again"
        )
    return load_file(str(p.weights))


def cache_dir() -> Path:
    return Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "pvmdnn")


def materialize(name_or_path: str | os.PathLike, root: str | os.PathLike | None = None) -> Path:
    """A run folder of the pretrained network (``config.yaml``, ``checkpoints/best.ckpt``), after the hash check.

    Written under ``root`` (default: ``$PVMDNN_CACHE`` or ``~/.cache/pvmdnn``) as ``<name>-<sha256[:12]>``; the
    checkpoint is rewritten from the checked weights at every call, so a changed cache cannot stand in for them.
    """
    p = find(name_or_path)
    state = load_state_dict(p)
    folder = Path(root or cache_dir()) / f"{p.name}-{p.sha256[:12]}"
    (folder / "checkpoints").mkdir(parents=True, exist_ok=True)
    import lightning

    checkpoint = {
        "state_dict": state,
        "hyper_parameters": p.record["hyper_parameters"],
        "epoch": int(p.record.get("epoch", 0)),
        "global_step": int(p.record.get("global_step", 0)),
        "pytorch-lightning_version": lightning.__version__,
        "pretrained": {"name": p.name, "sha256": p.sha256},
    }
    with atomic_open(folder / "checkpoints" / "best.ckpt", "wb") as f:
        torch.save(checkpoint, f)
    with atomic_open(folder / "config.yaml", "wb") as f:
        f.write(p.config.read_bytes())
    return folder


def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return _plain(dataclasses.asdict(value))
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def export(
    run_dir: str | os.PathLike,
    checkpoint: str | os.PathLike,
    name: str,
    out: str | os.PathLike = WEIGHTS_DIR,
    scores: dict[str, Any] | None = None,
) -> Pretrained:
    """Write ``name.safetensors``, ``.yaml`` and ``.json`` into ``out`` from a trained run's checkpoint."""
    from safetensors.torch import save_file

    ckpt = torch.load(checkpoint, map_location="cpu", weights_only=False)
    state = {k: v.detach().cpu().contiguous() for k, v in ckpt["state_dict"].items()}
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    weights = out / f"{name}.safetensors"
    with tempfile.TemporaryDirectory(dir=out) as tmp:
        save_file(state, str(Path(tmp) / weights.name))
        os.replace(Path(tmp) / weights.name, weights)
    weights.chmod(0o644)
    config = yaml.safe_load((Path(run_dir) / "config.yaml").read_text())
    config.pop("ckpt_path", None)
    (out / f"{name}.yaml").write_text(yaml.safe_dump(config, sort_keys=False))
    record = {
        "sha256": file_sha256(weights),
        "bytes": weights.stat().st_size,
        "source": {"run": Path(run_dir).name, "checkpoint": Path(checkpoint).name},
        "epoch": int(ckpt.get("epoch", 0)),
        "global_step": int(ckpt.get("global_step", 0)),
        "hyper_parameters": _plain(dict(ckpt["hyper_parameters"])),
        "scores": scores or {},
    }
    (out / f"{name}.json").write_text(json.dumps(record, indent=1) + "\n")
    return find(weights)


PRETRAINED_FLAG = "--pretrained"


def expand_pretrained(args: list[str], run_flag: bool = False) -> list[str]:
    """``args`` with ``--pretrained NAME`` replaced by the materialized run folder's flags.

    ``--config DIR/config.yaml --ckpt_path DIR/checkpoints/best.ckpt`` (put first, so later ``--config`` files
    and keys override it), or ``--run DIR`` with ``run_flag``. Arguments without the flag are returned as they are.
    """
    out, found = [], None
    i = 0
    while i < len(args):
        a = args[i]
        if a == PRETRAINED_FLAG or a.startswith(PRETRAINED_FLAG + "="):
            if a == PRETRAINED_FLAG:
                if i + 1 >= len(args):
                    raise PretrainedError(f"{PRETRAINED_FLAG} needs a name ({', '.join(available()) or 'none'})")
                found, i = args[i + 1], i + 2
            else:
                found, i = a.split("=", 1)[1], i + 1
            continue
        out.append(a)
        i += 1
    if found is None:
        return list(args)
    folder = materialize(found)
    if run_flag:
        return ["--run", str(folder), *out]
    given = any(a == "--ckpt_path" or a.startswith("--ckpt_path=") for a in out)
    ckpt = [] if given else ["--ckpt_path", str(folder / "checkpoints" / "best.ckpt")]
    return ["--config", str(folder / "config.yaml"), *ckpt, *out]


def load_module(name_or_path: str | os.PathLike):
    """The pretrained :class:`~pvmdnn.lightning_module.PVMDNNModule`, in eval mode, with its checked weights.

    Built from the record's hyper-parameters and the safetensors state dict: no pickled code runs.
    """
    from pvmdnn.lightning_module import PVMDNNModule

    p = find(name_or_path)
    state = load_state_dict(p)
    module = PVMDNNModule(**{k: v for k, v in p.record["hyper_parameters"].items() if not k.startswith("_")})
    module.load_state_dict(state)
    return module.eval()


def load_datamodule(name_or_path: str | os.PathLike, **init_args: Any):
    """The DataModule of the pretrained network's config (``init_args`` replace its keys, e.g. ``data_dir``)."""
    import importlib

    data = (yaml.safe_load(find(name_or_path).config.read_text()) or {})["data"]
    module, _, cls = data["class_path"].rpartition(".")
    return getattr(importlib.import_module(module), cls)(**{**(data.get("init_args") or {}), **init_args})

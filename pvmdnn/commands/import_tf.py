"""Import the authors' TensorFlow network into a run folder every command takes.

``pvmdnn-import-tf PREFIX --settings settings.ini --train_path TRAIN.npz --out DIR``

Reads a checkpoint written by the authors' TensorFlow 1 release (``PREFIX.index`` and ``PREFIX.data-*``; no
TensorFlow needed) and its ``settings.ini``, maps every tensor onto this project's network
(:mod:`pvmdnn.tf_import`) and writes a run folder that every command takes::

    DIR/config.yaml                  the run's LightningCLI config (dynamics: release, impl: reference)
    DIR/checkpoints/best.ckpt        a full Lightning checkpoint (the learned initial states included)
    DIR/import.json                  what was mapped to what, what was ignored, the release's ERS settings

    pvmdnn-test --config DIR/config.yaml --ckpt_path best --data.init_args.test_path ers/test_1.npz
    pvmdnn-evaluate --run DIR --ckpt best ...;  pvmdnn-report --config DIR/config.yaml --ckpt_path best
    pvmdnn-fit --config DIR/config.yaml --ckpt_path DIR/checkpoints/best.ckpt --trainer.max_epochs 1000

The trainer, logger and callbacks of the run's config come from ``--base_config`` (default
``configs/recorded.yaml``); the model block says the release's sizes and time constants (from
settings.ini), its dynamics, its mean loss, and the paper's ERS. A missing tensor, a wrong shape, a truncated
or corrupt data file (each tensor's CRC32C is checked) or a settings.ini that disagrees with the tensors or
the training file stops the import with one ``error:`` line naming the tensor or the key; ``DIR`` is written
only when everything checked out, and never over an existing folder.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import shutil
import tempfile
from pathlib import Path
from typing import Any

import yaml

from pvmdnn.cli import ArgumentParser, run_script
from pvmdnn.tf_checkpoint import read_bundle, read_index
from pvmdnn.tf_import import (
    ReleaseImportError,
    check_image_size,
    check_release_tensors,
    is_ignored,
    map_release_tensors,
    read_settings,
)

BASE_CONFIG = Path("configs") / "recorded.yaml"
CHECKPOINT = Path("checkpoints") / "best.ckpt"


def parse_args(args: list[str]):
    p = ArgumentParser(prog="pvmdnn-import-tf", description=__doc__.split("\n\n")[0])
    p.add_argument("prefix", help="the checkpoint prefix (PREFIX.index and PREFIX.data-00000-of-00001 exist)")
    p.add_argument("--settings", required=True, help="the release's settings.ini the network was trained with")
    p.add_argument("--train_path", required=True, help="the training .npz the network was trained on")
    p.add_argument("--out", required=True, help="the run folder to write (must not exist)")
    p.add_argument("--test_path", default=None, help="ERS test sequences for trainer.test, pvmdnn-report, ...")
    p.add_argument(
        "--base_config",
        default=str(BASE_CONFIG),
        help="the config whose trainer, logger and callbacks the run takes (default: %(default)s)",
    )
    return p.parse_args(args)


def run_config(
    base: dict[str, Any], settings, train_path: Path, codec_width: float | None, test_path: Path | None = None
) -> dict[str, Any]:
    """The run's config: ``base``'s trainer and data blocks with the release's model and the training file."""
    cfg = copy.deepcopy(base)
    model = cfg.setdefault("model", {})
    model["class_path"] = "pvmdnn.lightning_module.PVMDNNModule"
    init = model.setdefault("init_args", {}) or {}
    model["init_args"] = init
    init["visual"] = {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(settings.visual).items()}
    init["proprio"] = {k: list(v) for k, v in dataclasses.asdict(settings.proprio).items()}
    init.update(impl="reference", dynamics="release", lateral_timing="previous", loss_reduction="mean")
    init.setdefault("ers", {"window": 30, "iterations": 50, "lr": 0.1})
    data = cfg.setdefault("data", {})
    data["class_path"] = data.get("class_path") or "datamodules.SequenceDataModule"
    data_init = data.setdefault("init_args", {}) or {}
    data["init_args"] = data_init
    data_init["train_path"] = str(train_path)
    if test_path is not None:
        data_init["test_path"] = str(test_path)
    if codec_width is not None:
        data_init["codec_width"] = codec_width
    logger = (cfg.get("trainer") or {}).get("logger")
    if isinstance(logger, dict) and isinstance(logger.get("init_args"), dict):
        logger["init_args"]["name"] = "authors_finetune"  # pvmdnn-fit from the import logs here
    return cfg


def import_release(
    prefix: str, settings_path: str, train_path: str, out: str, base_config: str, test_path: str | None = None
) -> dict[str, Any]:
    """Check everything, then write the run folder ``out``; returns what ``import.json`` holds."""
    from datamodules import SequenceDataModule

    out_dir, base_path, train = Path(out), Path(base_config), Path(train_path).resolve()
    test = None if test_path is None else Path(test_path).resolve()
    if out_dir.exists():
        raise FileExistsError(f"--out {out_dir}: already exists (the importer never writes over a folder)")
    if not base_path.is_file():
        raise FileNotFoundError(f"--base_config {base_path}: no such file (run from a checkout, or pass one)")
    base = yaml.safe_load(base_path.read_text()) or {}
    settings = read_settings(settings_path)
    _, entries = read_index(prefix)
    dm = SequenceDataModule(train_path=str(train), test_path=None if test is None else str(test))
    dm.setup("fit")
    if test is not None:
        dm.setup("test")  # the test file is checked against the training file's codec before anything is written
    sizes = dm.model_sizes()
    if sizes["num_sequences"] != settings.num_sequences:
        raise ReleaseImportError(
            f"{settings.path}: [forTesting] originalNumberOfPrimitives = {settings.num_sequences}, but "
            f"{train} holds {sizes['num_sequences']} sequences"
        )
    check_image_size(settings, tuple(sizes["image_size"]), train)
    shapes = {name: e.shape for name, e in entries.items()}
    used = set(
        check_release_tensors(shapes, settings, num_joints=sizes["num_joints"], softmax_units=sizes["softmax_units"])
    )
    tensors = read_bundle(prefix)  # every tensor's CRC32C, the ignored ones too: a corrupt file is refused whole
    state = map_release_tensors({k: tensors[k] for k in used}, settings)
    ignored = sorted(set(tensors) - used)
    unknown = [n for n in ignored if not is_ignored(n)]

    from pvmdnn.lightning_module import PVMDNNModule

    codec_width = float(dm.codec.width) if getattr(dm, "codec_source", None) == "fit" else None
    config = run_config(base, settings, train, codec_width, test)
    init = config["model"]["init_args"]
    keys = ("impl", "dynamics", "lateral_timing", "loss_reduction", "ers")
    module = PVMDNNModule.from_datamodule(  # plain dicts, as the config says: the checkpoint holds no class
        dm, visual=init["visual"], proprio=init["proprio"], **{k: init[k] for k in keys}
    )
    missing, extra = module.network.load_state_dict(state, strict=False)
    if missing or extra:
        raise ReleaseImportError(f"the mapping leaves parameters {missing} unset and names {extra} unknown")
    report = {
        "checkpoint": str(Path(prefix).resolve()),
        "settings": str(settings.path.resolve()),
        "train_path": str(train),
        "mapped": {k: list(tensors[k].shape) for k in sorted(used)},
        "ignored": ignored,
        "ignored_unknown": unknown,
        "release_ers": settings.ers,
        "release_train_file": settings.train_file,
    }
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    try:
        save_checkpoint(module, dm, tmp / CHECKPOINT)
        (tmp / "config.yaml").write_text(yaml.safe_dump(config, sort_keys=False))
        (tmp / "import.json").write_text(json.dumps(report, indent=1) + "\n")
        tmp.chmod(0o755)
        tmp.rename(out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return report


def save_checkpoint(module, datamodule, path: Path) -> None:
    """A full Lightning checkpoint of ``module`` (weights, hyperparameters, a fresh optimiser state): what
    ``--ckpt_path`` of every command, ``pvmdnn-fit``'s resume included, loads."""
    import lightning as L

    from pvmdnn.cli import quiet_lightning

    quiet_lightning()
    trainer = L.Trainer(
        max_epochs=0,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        accelerator="cpu",
        devices=1,
        callbacks=[],
    )
    trainer.fit(module, datamodule=datamodule)
    path.parent.mkdir(parents=True, exist_ok=True)
    trainer.save_checkpoint(path)


def main(args: list[str] | None = None) -> dict[str, Any]:
    a = parse_args(list(args or []))
    report = import_release(a.prefix, a.settings, a.train_path, a.out, a.base_config, a.test_path)
    print(
        f"{a.out}: {len(report['mapped'])} tensors mapped, {len(report['ignored'])} ignored "
        f"({', '.join(report['ignored_unknown']) or 'Adam slots and the unused visual readout'}); "
        f"pvmdnn-test --config {Path(a.out) / 'config.yaml'} --ckpt_path best"
    )
    return report


def run() -> None:
    run_script(main)


if __name__ == "__main__":
    run()

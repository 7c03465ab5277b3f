"""The LightningCLI of the project (YAML configs with class_path/init_args, data-decided sizes linked)
and the entry wrapper that turns a user's mistake into one line of ``error: ...``."""

from __future__ import annotations

import argparse
import logging
import os
import re
import sys
import traceback
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from lightning.pytorch.cli import LightningArgumentParser, LightningCLI
from lightning.pytorch.utilities import rank_zero_info
from lightning.pytorch.utilities.exceptions import MisconfigurationException

# Sizes that the data decides, linked into the model instead of being written twice.
LINKED_SIZES = {
    "image_size": "image_size",
    "num_joints": "num_joints",
    "softmax_units": "softmax_units",
    "num_sequences": "num_sequences",
    "codec_kwargs": "codec",
}

TRACEBACK_FLAG = "--traceback"
TRACEBACK_ENV = "PVMDNN_TRACEBACK"
EPILOG = (
    f"On an error of the input (a data file, a config key, a checkpoint) the script prints one line "
    f"'error: ...' and exits with status 2; add {TRACEBACK_FLAG} (or set {TRACEBACK_ENV}=1) for the full traceback."
)


def _not_litlogger_tip(record: logging.LogRecord) -> bool:
    return "litlogger" not in str(record.msg)


def quiet_lightning() -> None:
    """Drop what a user need not read: Lightning's litlogger tip, the ``LeafSpec`` deprecation warning
    of its pytree helper, and LightningCLI's warning (with the whole ``sys.argv``) about ``args``."""
    rank_zero = logging.getLogger("lightning.pytorch.utilities.rank_zero")
    if _not_litlogger_tip not in rank_zero.filters:
        rank_zero.addFilter(_not_litlogger_tip)
    warnings.filterwarnings("ignore", message=r".*isinstance\(treespec, LeafSpec\)")
    warnings.filterwarnings("ignore", message=r".*LightningCLI's args parameter is intended")
    warnings.filterwarnings("ignore", message=r".*The dirpath has changed from")  # scoring a run: no new checkpoints


class UsageError(ValueError):
    """A command line or a run folder that the scripts cannot use (a missing checkpoint, a bad flag)."""


class ArgumentsError(UsageError):
    """An argument or config value the parser refused (an unknown key, a value of the wrong type)."""


def _user_errors() -> tuple[type[BaseException], ...]:
    """Exceptions of the user's making: bad files, config values, checkpoints, settings that diverge."""
    from pvmdnn.ers import ERSDivergenceError
    from pvmdnn.lightning_module import NonFiniteLossError

    return (
        ValueError,  # DataFileError, config values, a checkpoint of other sizes, torch's "Invalid learning rate"
        OSError,  # missing files and folders, permissions
        MisconfigurationException,
        NonFiniteLossError,
        ERSDivergenceError,
    )


def one_line(message: object) -> str:
    """A (possibly multi-line) message on one line: lines joined with ``; `` (or a space after a colon)."""
    lines = [s.strip() for s in str(message).strip().splitlines() if s.strip()]
    out = lines[0] if lines else ""
    for line in lines[1:]:
        out += (" " if out.endswith(":") else "; ") + line.lstrip("- ")
    return out


_STRUCTURE = ("Does not validate", "Subtypes:", "Errors:", "Given value type:")


def short_argument_error(message: object) -> str:
    """One line of a (jsonargparse) argument error: the key it is about and what was wrong with it.

    jsonargparse explains a bad value nested in a class's arguments as a tree of union subtypes
    tried; this keeps the innermost key path and the first reason, e.g.
    ``model.init_args.ers.window: Expected a <class 'int'>. Got value: abc``.
    """
    keys: list[str] = []
    detail = given = None
    class_level = False
    for raw in str(message).splitlines():
        line = raw.strip().lstrip("-").strip()
        match = re.match(r'Parser key "([^"]+)":\s*(.*)$', line)
        if match:
            keys.append(match.group(1))
            class_level = False
            line = match.group(2)
        if not line or line.startswith(_STRUCTURE) or "NoneType" in line:
            continue
        if line.startswith("Problem with given class_path"):
            if len(keys) == 1 and keys[0] in ("model", "data") and not class_level:
                keys.append("init_args")
                class_level = True
            continue
        if line.startswith("Given value:"):
            given = given or line.removeprefix("Given value:").strip()
        elif detail is None:
            detail = line
    if detail is None:
        return one_line(message)
    path = ".".join(keys)
    out = f"{path}: {detail}" if path else detail
    if given and "Got value" not in detail and not given.startswith(("NestedArg", "Namespace(")):
        out += f" (got {given})"
    return out


def run_script(main: Callable[[list[str]], Any], argv: Sequence[str] | None = None) -> None:
    """Run a script's ``main(argv)``; errors of the user's making print ``error: <message>`` and exit 2.

    Args:
        main: The script's entry function, called with the arguments (``--traceback`` removed).
        argv: The arguments; ``None``: ``sys.argv[1:]``.

    ``--traceback`` (anywhere on the command line) or ``PVMDNN_TRACEBACK=1`` prints the full
    traceback first. Any other exception (a bug) propagates with its traceback, as usual.
    """
    args = list(sys.argv[1:] if argv is None else argv)
    show = TRACEBACK_FLAG in args or os.environ.get(TRACEBACK_ENV, "").strip().lower() in ("1", "true", "yes")
    args = [a for a in args if a != TRACEBACK_FLAG]
    try:
        main(args)
    except _user_errors() as e:
        if show:
            traceback.print_exc()
        if isinstance(e, ArgumentsError):
            message = f"{short_argument_error(e)} (see --help)"
        elif "Does not validate against any of the Union subtypes" in str(e):  # a class rejected its arguments
            message = short_argument_error(e)
        else:
            message = one_line(e)
        print(f"error: {message}", file=sys.stderr, flush=True)
        raise SystemExit(2) from None


class ArgumentParser(argparse.ArgumentParser):
    """argparse whose errors raise :class:`ArgumentsError` (one line in :func:`run_script`), not print the usage."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("epilog", EPILOG)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> None:  # type: ignore[override]
        raise ArgumentsError(message)


def upgrade_run_config(config: dict, where: str = "the run's config.yaml") -> bool:
    """Rename or drop, in place, the keys a run's saved ``config.yaml`` of an earlier version spells differently.

    ``data.init_args.seed`` (the ERS sequences' seed) is now ``val_seed`` (the validation draw); the removed
    training aids ``model.init_args.fast_reset`` and ``sequence_chain`` are dropped where they are 0
    (:func:`pvmdnn.aids.drop_removed_aids`); ``model.init_args.ers`` in the flat layout (every option beside
    ``window``, e.g. ``layers: {motor: [...]}``) is rewritten into :class:`~pvmdnn.ers.ERSConfig`'s: the
    paper's settings and one ``extensions`` object (:func:`pvmdnn.ers.config.upgrade_mapping`).

    Args:
        config: The parsed ``config.yaml``.
        where: The file, for the error.

    Returns:
        Whether anything was changed.

    Raises:
        ValueError: A removed aid is on (non-zero): this version cannot reproduce the run's training.
    """
    from pvmdnn.aids import drop_removed_aids
    from pvmdnn.ers.config import LEGACY_KEYS, upgrade_mapping

    model = (config.get("model") or {}).get("init_args") or {}
    changed = drop_removed_aids(model, where)
    init = (config.get("data") or {}).get("init_args") or {}
    if "seed" in init:
        init["val_seed"] = init.pop("seed")
        changed = True
    ers = model.get("ers")
    if isinstance(ers, dict) and any(k in ers for k in LEGACY_KEYS):
        model["ers"] = upgrade_mapping(ers)
        changed = True
    return changed


def find_checkpoint(which: str, folders: Sequence[str | Path], flag: str = "--ckpt_path") -> Path:
    """A checkpoint file: ``which`` itself, or ``best`` / ``last`` found in a run's ``checkpoints/``.

    Args:
        which: A path, ``best`` (the newest ``best*.ckpt``, written by ``ClosedLoopCheckpoint``) or
            ``last`` (``last.ckpt``).
        folders: Run folders to search for ``best`` / ``last``, in order (the first one with a match wins).
        flag: The command-line flag that gave ``which``, for the error (``--ckpt_path``, ``--ckpt``).

    Raises:
        FileNotFoundError: One line naming the flag, the file or the folders searched, and what was expected.
    """
    if which not in ("best", "last"):
        path = Path(which)
        if not path.is_file():
            raise FileNotFoundError(f"{flag} {which}: no such checkpoint file")
        return path
    pattern = "best*.ckpt" if which == "best" else "last.ckpt"
    searched = []
    for folder in folders:
        ckpts = Path(folder) / "checkpoints"
        searched.append(str(ckpts))
        found = sorted(ckpts.glob(pattern), key=lambda p: p.stat().st_mtime)
        if found:
            return found[-1]
    where = ", ".join(searched) or "no run folder"
    raise FileNotFoundError(f"{flag} {which}: no {pattern} in {where}")


class PVMDNNCLI(LightningCLI):
    """LightningCLI with the data → model links and the run-level options of the scripts.

    Extra top-level keys: ``ckpt_path`` and ``test_after_fit`` (run ``trainer.test``, the ERS
    scores, after training). Both are saved with the run's config, so a saved ``config.yaml`` can
    be passed back as ``--config``.

    A softmax codec that the datamodule fitted from the training codes (``codec_source == "fit"``)
    is written into the run's saved config as ``data.init_args.codec_width`` (the model holds it in
    ``model.init_args.codec``, which the link fills and the saved config leaves out), so the
    saved config rebuilds the same codec without fitting, and the checkpoint holds it as the
    model's ``codec`` hyperparameter.

    ``--ckpt_path last`` resumes the newest ``version_*/checkpoints/last.ckpt`` of the configured
    TensorBoard logger (``save_dir``/``name``) and keeps logging into that version; the resumed
    run's config is saved beside the first as ``config.resume<k>.yaml`` (nothing is overwritten).

    With ``command="fit"`` (training), ``--ckpt_path last`` / ``best`` resumes the newest
    ``version_*/checkpoints/last.ckpt`` / ``best*.ckpt`` of the configured TensorBoard logger
    (``save_dir``/``name``) and keeps logging into that version; the resumed run's config is saved
    beside the first as ``config.resume<k>.yaml`` (nothing is overwritten). With any other command
    (scoring a trained run) ``--ckpt_path`` is required: a path, or ``best`` / ``last`` of the run
    whose ``config.yaml`` is given (else the newest version of the configured logger), resolved to a
    file before anything is loaded; ``test_after_fit`` is accepted (saved configs hold it) but hidden.

    Args:
        command: ``"fit"`` or the name of the scoring script (``"test"``, ``"ers"``, ``"report"``).
        no_logger: Replace the config's ``trainer.logger`` by ``false`` (scoring writes no new
            ``version_N`` folder).
    """

    def __init__(self, *args, command: str = "fit", no_logger: bool = False, **kwargs) -> None:
        quiet_lightning()
        self.command = command
        self.no_logger = no_logger
        kwargs.setdefault("subclass_mode_model", True)
        kwargs.setdefault("subclass_mode_data", True)
        kwargs.setdefault("auto_configure_optimizers", False)
        kwargs.setdefault("run", False)
        parser_kwargs = dict(kwargs.pop("parser_kwargs", None) or {})
        parser_kwargs.setdefault("exit_on_error", False)  # argument errors raise: one line in run_script
        parser_kwargs.setdefault("epilog", EPILOG)
        super().__init__(*args, parser_kwargs=parser_kwargs, **kwargs)

    def parse_arguments(self, parser: LightningArgumentParser, args: Any) -> None:
        if args is None or isinstance(args, (list, tuple)):
            args = self._upgraded_config_args(list(sys.argv[1:] if args is None else args))
        try:
            super().parse_arguments(parser, args)
        except argparse.ArgumentError as e:  # jsonargparse with exit_on_error=False
            raise ArgumentsError(str(e)) from None

    def add_arguments_to_parser(self, parser: LightningArgumentParser) -> None:
        for source, target in LINKED_SIZES.items():
            parser.link_arguments(f"data.{source}", f"model.init_args.{target}", apply_on="instantiate")
        if self.command == "fit":
            parser.add_argument(
                "--ckpt_path",
                type=str | None,
                default=None,
                help="Checkpoint to resume from (a path, or 'last' / 'best').",
            )
            parser.add_argument(
                "--test_after_fit",
                type=bool,
                default=True,
                help="Run trainer.test (ERS scores) on the best checkpoint after fitting.",
            )
        else:
            parser.add_argument(
                "--ckpt_path",
                type=str | None,
                default=None,
                help="Required. Checkpoint of scripts/fit.py: a path, or 'best' / 'last' of the run whose config.yaml "
                "is given as --config.",
            )
            parser.add_argument("--test_after_fit", type=bool, default=True, help=argparse.SUPPRESS)

    def instantiate_classes(self) -> None:
        super().instantiate_classes()
        dm = getattr(self, "datamodule", None)
        if getattr(dm, "codec_source", None) == "fit":
            data = self.config.get("data")
            if data is not None and data.get("init_args") is not None:
                data.init_args.codec_width = float(dm.codec.width)

    def logger_root(self) -> Path | None:
        """``save_dir/name`` of the configured TensorBoard-like logger, or ``None``."""
        logger = self.config.trainer.get("logger")
        init = getattr(logger, "init_args", None) if logger not in (None, True, False) else None
        if init is None or not hasattr(init, "save_dir"):
            return None
        return Path(init.save_dir) / (init.get("name") or "lightning_logs")

    def _upgraded_config_args(self, args: list[str]) -> list[str]:
        """``args`` with each ``--config`` file of an earlier version replaced by an upgraded copy.

        A run folder's saved ``config.yaml`` written by an earlier version (see :func:`upgrade_run_config`)
        is read through a rewritten copy in a temporary folder; the file itself is never changed, and
        ``--ckpt_path best`` / ``last`` still look in its own folder.
        """
        import tempfile

        import yaml

        self._config_origins: dict[str, Path] = {}
        out = list(args)
        for i, arg in enumerate(args):
            inline = arg.startswith("--config=")
            if not (inline or (arg == "--config" and i + 1 < len(args))):
                continue
            value = arg.split("=", 1)[1] if inline else args[i + 1]
            path = Path(value)
            try:
                cfg = yaml.safe_load(path.read_text()) if path.is_file() else None
            except (OSError, yaml.YAMLError):
                continue  # the parser names the file and the problem
            if not isinstance(cfg, dict) or not upgrade_run_config(cfg, str(path)):
                continue
            copy = Path(tempfile.mkdtemp(prefix="pvmdnn_config_")) / path.name
            copy.write_text(yaml.safe_dump(cfg, sort_keys=False))
            self._config_origins[str(copy)] = path
            rank_zero_info(f"{path}: written by an earlier version; read with its keys upgraded (file unchanged)")
            if inline:
                out[i] = f"--config={copy}"
            else:
                out[i + 1] = str(copy)
        return out

    def run_folders(self) -> list[Path]:
        """Where ``--ckpt_path best`` / ``last`` of a scoring command looks: the folders of the
        ``--config`` files (the last first), then the newest ``version_*`` of the configured logger."""
        origins = getattr(self, "_config_origins", {})
        configs = [origins.get(str(c), Path(str(c))) for c in reversed(self.config.get("config") or [])]
        folders = [c.parent for c in configs]
        root = self.logger_root()
        if root is not None:
            folders += sorted(root.glob("version_*"), key=lambda p: p.stat().st_mtime, reverse=True)
        return folders

    def before_instantiate_classes(self) -> None:
        ckpt = self.config.get("ckpt_path")
        if self.no_logger:
            self.config.trainer.logger = False
        if self.command != "fit":
            if ckpt is None:
                raise UsageError(
                    f"scripts/{self.command}.py needs --ckpt_path (a checkpoint written by scripts/fit.py)"
                )
            self.config.ckpt_path = str(find_checkpoint(ckpt, self.run_folders()))
            return
        logger = self.config.trainer.get("logger")
        init = getattr(logger, "init_args", None) if logger not in (None, True, False) else None
        if init is not None and "default_hp_metric" in init:
            init.default_hp_metric = False  # no hp_metric = -1 placeholder in TensorBoard
        if ckpt not in ("last", "best"):
            return
        root = self.logger_root()
        if root is None:
            return  # no versioned logger to search: Lightning resolves 'last' in the checkpoint folder
        pattern = "last.ckpt" if ckpt == "last" else "best*.ckpt"
        found = sorted(root.glob(f"version_*/checkpoints/{pattern}"), key=lambda p: p.stat().st_mtime)
        if not found:
            raise FileNotFoundError(f"--ckpt_path {ckpt}: no version_*/checkpoints/{pattern} under {root}")
        path = found[-1]
        init.version = path.parents[1].name.removeprefix("version_")
        if init.version.isdigit():
            init.version = int(init.version)
        self.config.ckpt_path = str(path)
        k = 1
        while (path.parents[1] / f"config.resume{k}.yaml").exists():
            k += 1
        self.save_config_kwargs["config_filename"] = f"config.resume{k}.yaml"

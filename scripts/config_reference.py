"""Write docs/configuration.md: every config key, one row each, with its default and meaning.

``python scripts/config_reference.py [--out docs/configuration.md] [--check]``. The rows come from the
signatures and Google-style docstrings of the classes the configs instantiate, so the page cannot drift
from the code; ``--check`` exits 1 when the page on disk differs (the test suite runs it).
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pvmdnn.ers.config import CONDITION_KEYS, MODALITIES, SHARED_KEYS  # noqa: E402

#: Keys beyond the paper (docs/extensions.md says what each one buys); every other model key is the paper's
#: or an implementation choice that does not change what is computed.
EXTENSIONS = {
    "model": {
        "vision_weight",
        "motor_weight",
        "teacher_forcing",
        "teacher_forcing_epochs",
        "vision_bias_from_data",
        "intention_dropout",
        "pathway_reset",
        "pathway_swap",
        "aid_pathways",
        "slow_state_penalty",
        "lr_scales",
        "lr_scheduler",
        "loss_reduction",
        "lateral_timing",
    },
    "ers": {"extensions"},
    # every key of model.init_args.ers.extensions (and of its condition blocks) is beyond the paper
    "ers.extensions": {*CONDITION_KEYS, *MODALITIES, *SHARED_KEYS},
}
SKIP = {"self", "args", "kwargs"}


def docstring_args(obj: object) -> dict[str, str]:
    """``name -> first sentence`` of the ``Args:`` section of a Google-style docstring."""
    doc = inspect.getdoc(obj) or ""
    match = re.search(r"^(Args|Attributes):\n(.*?)(?:\n\S|\Z)", doc, re.S | re.M)
    if not match:
        return {}
    out: dict[str, str] = {}
    name = None
    for line in match.group(2).splitlines():
        head = re.match(r"^    (\w+)(?: \([^)]*\))?: ?(.*)$", line)
        if head:
            name = head.group(1)
            out[name] = head.group(2)
        elif name and line.startswith("        ") and not line.strip().startswith(("u_", "U_", "λ ·")):
            out[name] += " " + line.strip()
        elif name and not line.strip():
            name = None  # a blank line ends the text the first sentence is taken from
    return {k: first_sentence(v) for k, v in out.items()}


def first_sentence(text: str) -> str:
    """The text up to its first full stop (not one of "e.g.", "i.e.", "Eq."), at most about 160 characters."""
    text = " ".join(text.split()).replace("``", "`")
    text = re.sub(r":\w+:`~?([\w.]+)`", r"`\1`", text)  # Sphinx roles: :class:`~a.B` -> `a.B`
    end = len(text)
    for match in re.finditer(r"\.(\s|$)", text):
        if not re.search(r"(e\.g|i\.e|Eq|cf|vs|etc)$", text[: match.start()]):
            end = match.start()
            break
    sentence = text[:end]
    return sentence if len(sentence) <= 160 else sentence[:157].rsplit(" ", 1)[0] + " …"


def show(value: object) -> str:
    if value is inspect.Parameter.empty:
        return "required"
    if isinstance(value, type):
        return value.__module__ + "." + value.__qualname__
    text = repr(value) if not isinstance(value, str) else value
    if callable(value) and not isinstance(value, str):
        text = getattr(value, "__qualname__", text)
    return "`" + text.replace("|", "\\|") + "`"


def rows_of(
    cls: type, prefix: str, group: str | None, linked: set[str] = frozenset(), more: tuple[type, ...] = ()
) -> list[str]:
    """One table row per argument of ``cls``; ``more`` are classes whose ``Args:`` document some of them."""
    docs = {k: v for c in more for k, v in docstring_args(c).items()}
    for base in reversed(cls.__mro__):  # a dataclass's inherited fields are documented by its base
        if "__doc__" in vars(base) and base is not object:
            docs |= docstring_args(base)
    docs |= docstring_args(cls) | docstring_args(cls.__init__)
    rows = []
    if dataclasses.is_dataclass(cls):
        params = [
            (f.name, f.default if f.default is not dataclasses.MISSING else inspect.Parameter.empty)
            for f in dataclasses.fields(cls)
        ]
    else:
        params = [(n, p.default) for n, p in inspect.signature(cls.__init__).parameters.items() if n not in SKIP]
    for name, default in params:
        kind = "extension" if group and name in EXTENSIONS.get(group, ()) else ("paper" if group else "")
        meaning = docs.get(name, "")
        if name in linked:
            meaning, kind, value = "linked from the data, never written in configs", "", "from the data"
        else:
            value = show(default)
        rows.append(f"| `{prefix}{name}` | {value} | {kind} | {meaning} |")
    return rows


def build() -> str:
    import callbacks
    from datamodules import PrimitivesDataModule, SequenceDataModule
    from pvmdnn.aids import TrainingAids
    from pvmdnn.config import ProprioceptivePathwayConfig, VisualPathwayConfig
    from pvmdnn.ers import ERSConfig
    from pvmdnn.ers.config import ConditionExtensions, ERSExtensions
    from pvmdnn.lightning_module import PVMDNNModule

    head = "| key | default | paper / extension | meaning |\n| --- | --- | --- | --- |"
    linked = {"image_size", "num_joints", "softmax_units", "num_sequences", "codec"}
    parts = [
        "# Configuration reference",
        "",
        "Every key of the YAML configs, one row each. Made by `python scripts/config_reference.py` from the code's",
        "signatures and docstrings (the test suite checks it is current); the docstrings say more. *paper*: the",
        "paper's setting or a choice that does not change what it computes; *extension*: beyond the paper, off by",
        "default ([extensions.md](extensions.md) says what each buys).",
        "",
        "## The model: `model.init_args` (`pvmdnn.lightning_module.PVMDNNModule`)",
        "",
        head,
        *rows_of(PVMDNNModule, "", "model", linked, (TrainingAids,)),
        "",
        "### `model.init_args.visual` (`pvmdnn.config.VisualPathwayConfig`)",
        "",
        head,
        *rows_of(VisualPathwayConfig, "visual.", "visual"),
        "",
        "### `model.init_args.proprio` (`pvmdnn.config.ProprioceptivePathwayConfig`)",
        "",
        head,
        *rows_of(ProprioceptivePathwayConfig, "proprio.", "proprio"),
        "",
        "### `model.init_args.ers` (`pvmdnn.ers.ERSConfig`)",
        "",
        head,
        *rows_of(ERSConfig, "ers.", "ers"),
        "",
        "#### `model.init_args.ers.extensions` (`pvmdnn.ers.config.ERSExtensions`)",
        "",
        "Everything beyond the paper's ERS, `null` by default (none). A per-condition key set here holds for every",
        "condition; a condition's block below sets it for that condition alone.",
        "",
        head,
        *rows_of(ERSExtensions, "ers.extensions.", "ers.extensions"),
        "",
        "#### `model.init_args.ers.extensions.{vision,motor,both}` (`pvmdnn.ers.config.ConditionExtensions`)",
        "",
        "One condition's extensions (ERS on vision, on the joints, on both); a key left `null` takes the",
        "`extensions` level's value, else the paper's.",
        "",
        head,
        *rows_of(ConditionExtensions, "ers.extensions.<condition>.", "ers.extensions"),
        "",
        "## The data: `data.init_args`",
        "",
        "### `datamodules.PrimitivesDataModule` (the MuJoCo primitives)",
        "",
        head,
        *rows_of(PrimitivesDataModule, "", None),
        "",
        "### `datamodules.SequenceDataModule` (your `.npz` files)",
        "",
        head,
        *rows_of(SequenceDataModule, "", None),
        "",
        "## Callbacks: `trainer.callbacks`",
        "",
    ]
    for name in callbacks.__all__:
        cls = getattr(callbacks, name)
        summary = first_sentence((inspect.getdoc(cls) or "").split("\n\n")[0])
        parts += [f"### `callbacks.{name}`", "", summary + ".", ""]
        if "__init__" not in vars(cls):
            base = cls.__mro__[1]
            parts += [f"Takes the arguments of `{base.__module__.split('.')[0]}`'s `{base.__qualname__}`.", ""]
            continue
        rows = rows_of(cls, "", None)
        parts += [head, *rows, ""] if rows else []
    parts += [
        "## Run-level keys",
        "",
        "| key | default | meaning |",
        "| --- | --- | --- |",
        "| `ckpt_path` | `null` | a checkpoint to resume from (a path, `last` or `best`) |",
        "| `test_after_fit` | `true` | run `trainer.test` (the ERS scores) on the best checkpoint after fitting |",
        "| `seed_everything` | | the seed of torch, numpy and Python's generators |",
        "| `trainer.*` | | any `lightning.Trainer` argument |",
        "",
    ]
    return "\n".join(parts)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "configuration.md")
    parser.add_argument("--check", action="store_true", help="exit 1 if the page on disk is not current")
    args = parser.parse_args(argv)
    text = build()
    if args.check:
        current = args.out.read_text() if args.out.is_file() else ""
        if current != text:
            print(f"{args.out} is not current: run python scripts/config_reference.py", file=sys.stderr)
            return 1
        return 0
    args.out.write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

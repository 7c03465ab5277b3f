"""Held-out ERS evaluation of trained runs, per draw of the test (or validation) split.

    pvmdnn-evaluate --run RUN_DIR [--ckpt best|last|PATH] [--grid ablation|leave_one_out|iterations|convergence]
        [--split test|val] [--draws 1,2,3] [--out FILE.json]
    pvmdnn-evaluate --runs RUN_A RUN_B ... --out FILE.json [--split ...] [--draws ...]
    pvmdnn-evaluate ... --ers_from CONFIG_OR_RUN     # every run under that config's ERS (compare trainings)

``RUN_DIR`` is a training's log folder (``runs/<name>/version_<k>``, holding ``config.yaml`` and
``checkpoints/``). Each row of the grid is an ERS setting; each (run, row, draw) is scored as
``trainer.test`` scores the test split (:func:`~pvmdnn.scoring.ers_scores`,
all four conditions, the run's ``test_steps``) and appended to the JSON results file at once, so an
interrupted evaluation resumes where it stopped: rows already in the file (same run, row, split,
draw, settings and weights) are not recomputed; a run retrained in the same folder is scored again.
A Markdown table (mean and min-max over the draws) is printed and written beside the JSON file.

Grids (:data:`GRIDS`) are data: row name -> ERS overrides, applied to the run's own ERS settings
(``base: run``, the default) or to the paper's plain ERS at the run's window, iterations and lr
(``base: paper``); ``recognition_layers`` may be given too. ``ablation`` is made from the run's
config: the paper's plain ERS, each extension of the run's ERS added to it alone, then all of the
run's; ``leave_one_out`` the run's ERS without each of them. ``--runs`` compares trainings on the plain
and the full rows; ``--ers_from`` scores every run with another config's ERS settings (``ers`` and
``recognition_layers``, e.g. ``configs/quick.yaml``), so that trainings are compared under one ERS.
Further arguments go to the LightningCLI (e.g. ``--data.init_args.data_dir DIR``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import yaml
from tqdm import tqdm

from datamodules.sequence_datamodule import draws_of
from datamodules.sequences import write_json_atomic
from pvmdnn import scoring
from pvmdnn.checkpointing import load_weights, weights_digest
from pvmdnn.cli import PVMDNNCLI, ArgumentParser, find_checkpoint, run_script, upgrade_run_config
from pvmdnn.ers import MODALITIES, ERSConfig
from pvmdnn.ers.config import CONDITION_KEYS, PAPER_KEYS, SHARED_KEYS
from pvmdnn.evaluation import CONDITIONS, cross_modal_ratios
from pvmdnn.network import SLOW_LAYERS

PLAIN = "paper ERS"
FULL = "run's ERS (all)"
#: Settings of the paper's ERS that every row takes from the run (the paper: W = 30, 50 iterations, lr 0.1).
SHARED = ("window", "iterations", "lr")
#: Keys of ``ers.extensions`` that go together in one ablation row (a key not named here is a row of its own);
#: a row sets them as the run does, at the ``extensions`` level and in every condition's block.
EXTENSIONS: dict[str, tuple[str, ...]] = {
    "layers": ("layers",),
    "start_layers": ("start_layers",),
    "unoptimised_start": ("unoptimised_start",),
    "subspace": ("subspace", "subspace_scale", "subspace_prior"),
    "start_intentions": ("start_intentions",),
    "proposals": ("proposals", "proposal_candidates"),
}
RECOGNITION = "recognition_layers"
Row = dict[str, Any]  # ERSConfig overrides, plus optional "base" ("run" or "paper") and "recognition_layers"


def extension_groups() -> dict[str, tuple[str, ...]]:
    """Every key of ``ers.extensions`` grouped as in :data:`EXTENSIONS`, then the paper's ERSConfig keys beyond
    :data:`SHARED` (a run may set those differently from the paper too), one row each."""
    named = {k for keys in EXTENSIONS.values() for k in keys}
    rest = {k: (k,) for k in (*CONDITION_KEYS, *SHARED_KEYS) if k not in named}
    paper = {k: (k,) for k in PAPER_KEYS if k not in SHARED}
    return {**EXTENSIONS, **rest, **paper}


def _differs(a: object, b: object) -> bool:
    return json.dumps(a, sort_keys=True, default=str) != json.dumps(b, sort_keys=True, default=str)


def _setting(config: ERSConfig, key: str) -> Any:
    """A paper or shared extension key's value, or a per-condition key as each condition sets it."""
    if key in CONDITION_KEYS:
        return {m: config.setting(m, key) for m in MODALITIES}
    return getattr(config, key)


def _extensions_where(config: ERSConfig, keep: Callable[[str], bool]) -> dict[str, Any]:
    """``config``'s ``extensions`` mapping with only the keys ``keep`` accepts, at the top level and in each
    condition's block (empty blocks dropped)."""
    ext = config.extensions_mapping() or {}
    out = {k: v for k, v in ext.items() if k not in MODALITIES and keep(k)}
    for m in MODALITIES:
        block = {k: v for k, v in (ext.get(m) or {}).items() if keep(k)}
        if block:
            out[m] = block
    return out


def _only(config: ERSConfig, keys: tuple[str, ...]) -> Row:
    """The overrides that give the paper's ERS these keys of ``config`` (an ``extensions`` mapping of them)."""
    if all(k in PAPER_KEYS for k in keys):
        return {k: getattr(config, k) for k in keys}
    return {"extensions": _extensions_where(config, lambda k: k in keys)}


def _without(config: ERSConfig, keys: tuple[str, ...]) -> Row:
    """The overrides that give ``config`` with these keys at the paper's setting (dropped from ``extensions``)."""
    if all(k in PAPER_KEYS for k in keys):
        paper = ERSConfig()
        return {k: getattr(paper, k) for k in keys}
    return {"extensions": _extensions_where(config, lambda k: k not in keys) or None}


def _extended(model) -> list[tuple[str, tuple[str, ...]]]:
    """The extension groups (:func:`extension_groups`) in which the run's ERS differs from the paper's."""
    run, paper = model.ers_config, ERSConfig()
    groups = extension_groups().items()
    return [(name, keys) for name, keys in groups if any(_differs(_setting(run, k), _setting(paper, k)) for k in keys)]


def ablation_grid(model) -> dict[str, Row]:
    """The paper's plain ERS, the paper's plus each of the run's ERS extensions alone, then all of the run's."""
    rows: dict[str, Row] = {PLAIN: {"base": "paper"}}
    for name, keys in _extended(model):
        rows[f"paper + {name}"] = {"base": "paper", **_only(model.ers_config, keys)}
    if _differs(model.recognition_layers, list(SLOW_LAYERS)):
        rows[f"paper + {RECOGNITION}"] = {"base": "paper", RECOGNITION: model.recognition_layers}
    rows[FULL] = {"base": "run"}
    return rows


def leave_one_out_grid(model) -> dict[str, Row]:
    """The run's ERS, the run's without each of its extensions (that one at the paper's setting), then the
    paper's plain ERS: what each extension adds to the others, where the ablation grid gives what it adds alone."""
    rows: dict[str, Row] = {FULL: {"base": "run"}}
    for name, keys in _extended(model):
        rows[f"run's without {name}"] = {"base": "run", **_without(model.ers_config, keys)}
    if _differs(model.recognition_layers, list(SLOW_LAYERS)):
        rows[f"run's without {RECOGNITION}"] = {"base": "run", RECOGNITION: list(SLOW_LAYERS)}
    rows[PLAIN] = {"base": "paper"}
    return rows


def compare_grid(model) -> dict[str, Row]:
    """The rows ``--runs`` compares trainings on: the paper's plain ERS and the run's own."""
    return {PLAIN: {"base": "paper"}, FULL: {"base": "run"}}


#: A row's convergence test off (the run's own ``stop_improvement`` / ``stop_error``, if any, replaced).
FIXED: Row = {"stop_improvement": 0.0, "stop_error": 0.0}
#: Grid name -> rows (or a function of the model giving them).
GRIDS: dict[str, dict[str, Row] | Callable[[Any], dict[str, Row]]] = {
    "ablation": ablation_grid,
    "leave_one_out": leave_one_out_grid,
    # trainer.test's time against its scores at the paper's window: fixed iterations and the convergence test
    # (ers.extensions.stop_improvement over stop_patience = 5 updates, at most 50), cheapest rows first
    "iterations": {
        "W = 30, 10 iterations": {"window": 30, "iterations": 10, **FIXED},
        "W = 30, ≤ 50, stop at 5 %": {"window": 30, "iterations": 50, **FIXED, "stop_improvement": 0.05},
        "W = 30, ≤ 50, stop at 1 %": {"window": 30, "iterations": 50, **FIXED, "stop_improvement": 0.01},
        "W = 30, 20 iterations": {"window": 30, "iterations": 20, **FIXED},
        "W = 30, 50 iterations": {"window": 30, "iterations": 50, **FIXED},
    },
    # the run's own ERS at its window, with its iteration count fixed, against cheaper settings (choose on val)
    "convergence": {
        "fixed iterations": FIXED,
        "stop at 5 %": {**FIXED, "stop_improvement": 0.05},
        "stop at 2 %": {**FIXED, "stop_improvement": 0.02},
        "half the iterations, fixed": {"iterations_scale": 0.5, **FIXED},
    },
}


def row_settings(model, row: Row) -> tuple[ERSConfig, list[str] | dict[str, list[str]]]:
    """The ERS config and the recognition layers of a row for this model."""
    row = dict(row)
    base = row.pop("base", "run")
    layers = row.pop(RECOGNITION, None)
    run = model.ers_config
    if "iterations_scale" in row:
        row["iterations"] = max(1, round(run.iterations * row.pop("iterations_scale")))
    if base == "paper":
        config = ERSConfig(**{k: getattr(run, k) for k in SHARED})
        layers = list(SLOW_LAYERS) if layers is None else layers
    elif base == "run":
        config = run
        layers = model.recognition_layers if layers is None else layers
    else:
        raise ValueError(f"a grid row's base must be 'run' or 'paper', got {base!r}")
    try:
        return config.replace(**row), layers
    except (TypeError, ValueError) as e:
        raise ValueError(f"grid row {row}: {e}") from e


# ---------------------------------------------------------------------- runs
def run_config(run_dir: Path) -> Path:
    """The run's ``config.yaml``, a config of an earlier version upgraded (:func:`pvmdnn.cli.upgrade_run_config`)."""
    path = run_dir / "config.yaml"
    if not path.is_file():
        raise SystemExit(f"--run {run_dir}: no config.yaml (expected a training's log folder runs/<name>/version_<k>)")
    cfg = yaml.safe_load(path.read_text())
    try:
        if not upgrade_run_config(cfg, str(path)):
            return path
    except ValueError as e:
        raise SystemExit(str(e)) from e
    fixed = Path(tempfile.mkdtemp(prefix="evaluate_")) / "config.yaml"
    fixed.write_text(yaml.safe_dump(cfg, sort_keys=False))
    return fixed


def load_run(run_dir: Path, ckpt: str, cli_args: list[str]):
    """(model with the checkpoint's weights, its DataModule, the checkpoint path)."""
    config, path = run_config(run_dir), find_checkpoint(ckpt, [run_dir], flag="--ckpt")
    args = ["--config", str(config), "--trainer.logger", "false", "--test_after_fit", "false"]
    cli = PVMDNNCLI(args=args + cli_args, save_config_callback=None)
    try:
        load_weights(cli.model, path)
    except (FileNotFoundError, ValueError) as e:
        raise SystemExit(f"--ckpt {path}: {e}") from e
    return cli.model.eval(), cli.datamodule, path


def ers_arguments(source: Path) -> list[str]:
    """LightningCLI arguments that give a run the ERS of ``source`` (a config YAML or a run folder): its
    ``model.init_args.ers`` with every key said (the paper's where it has none) and its ``recognition_layers``."""
    path = run_config(source) if source.is_dir() else source
    if not path.is_file():
        raise SystemExit(f"--ers_from {source}: no such file (expected a config YAML or a run folder)")
    try:
        cfg = yaml.safe_load(path.read_text()) or {}
        init = (cfg.get("model") or {}).get("init_args") or {}
        ers = ERSConfig() if init.get("ers") is None else ERSConfig.from_mapping(init["ers"])
    except (yaml.YAMLError, AttributeError, TypeError, ValueError) as e:
        raise SystemExit(f"--ers_from {path}: model.init_args.ers: {e}") from e
    return [
        "--model.init_args.ers",
        json.dumps(_plain(dataclasses.asdict(ers))),
        "--model.init_args.recognition_layers",
        json.dumps(init.get(RECOGNITION)),
    ]


# ---------------------------------------------------------------------- scores
def _plain(obj: Any) -> Any:
    return json.loads(json.dumps(obj, default=str))


def comparable(settings: dict[str, Any] | None) -> Any:
    """A record's ``settings`` with its ERS as every condition resolves it, so that a record written with the
    flat ``ers`` layout of earlier versions still matches the same settings in the current layout."""
    if not isinstance(settings, dict) or not isinstance(settings.get("ers"), dict):
        return settings
    try:
        ers = ERSConfig.from_mapping(settings["ers"]).resolved()
    except (TypeError, ValueError):
        return settings
    return _plain({**settings, "ers": ers})


def record_key(record: dict[str, Any]) -> tuple:
    return record["run"], record["row"], record["split"], record["draw"]


def load_records(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    try:
        data = json.loads(path.read_text())
        return list(data["records"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise SystemExit(f"--out {path}: not a results file of scripts/evaluate.py ({e}); move it away") from e


def save_records(path: Path, records: list[dict[str, Any]]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(path, {"records": records})


def evaluate(
    runs: list[Path],
    grid: str,
    split: str,
    draws: list[int] | None,
    out: Path,
    ckpt: str = "best",
    cli_args: list[str] | None = None,
    progress: bool = True,
    only: list[str] | None = None,
) -> list[dict[str, Any]]:
    """Score every (run, row, draw) not yet in ``out`` and append it there; return the records of this grid."""
    records = load_records(out)
    index = {record_key(r): i for i, r in enumerate(records)}
    wanted: list[tuple] = []
    for run_dir in runs:
        model, dm, path = load_run(run_dir, ckpt, list(cli_args or []))
        rows = compare_grid if grid == "runs" else GRIDS[grid]
        rows = rows(model) if callable(rows) else rows
        if only:
            unknown = [name for name in only if name not in rows]
            if unknown:
                raise SystemExit(f"--rows {unknown}: the {grid} grid's rows are {list(rows)}")
            rows = {name: row for name, row in rows.items() if name in only}
        available = sorted(set(draws_of(dm.split_data(split)).tolist()))
        chosen = available if draws is None else draws
        missing = [d for d in chosen if d not in available]
        if missing:
            raise SystemExit(f"--draws {missing}: the {split} split holds draws {available}")
        train, gestures = dm.training_batch(), dm.sequence_info["gesture"]
        digest = weights_digest(model)
        todo = []
        for name, row in rows.items():
            config, layers = row_settings(model, row)
            settings = _plain(
                {
                    "ers": dataclasses.asdict(config),
                    RECOGNITION: layers,
                    "steps": model.test_steps,
                    "ckpt": str(path),
                    "weights": digest,  # a run retrained in the same folder is scored again
                }
            )
            for draw in chosen:
                key = (str(run_dir), name, split, int(draw))
                wanted.append(key)
                if key in index and comparable(records[index[key]].get("settings")) == comparable(settings):
                    continue
                todo.append((name, config, layers, settings, int(draw)))
        bar = tqdm(total=len(todo), desc=f"{run_dir.name} {grid}/{split}", disable=not progress, dynamic_ncols=True)
        references: dict[str, tuple] = {}
        for name, config, layers, settings, draw in todo:
            if name not in references:
                references = {
                    name: scoring.ers_references(model.network, train, gestures, config, layers, model.device)
                }
            recognition, subspace = references[name]
            batch = dm.split_batch(split, draw)

            def step(t: int, total: int, err, name=name, draw=draw, bar=bar) -> None:
                if t % 10 == 0 or t == total - 1:
                    bar.set_postfix_str(f"{name}, draw {draw}: step {t + 1}/{total}")

            start = time.perf_counter()
            scores = scoring.ers_scores(
                model.network,
                model.codec,
                batch,
                config,
                list(CONDITIONS),
                model.test_steps,
                recognition,
                subspace,
                step,
                model.device,
            )
            seconds = time.perf_counter() - start
            record = {
                "run": str(run_dir),
                "row": name,
                "split": split,
                "draw": draw,
                "sequences": int(batch["vision"].shape[0]),
                "settings": settings,
                "scores": scores,
                "ratios": cross_modal_ratios(scores),
                "seconds": seconds,
                "finished": time.time(),
                "chance": {"recognition": 1 / len(gestures), "gesture_type": 1 / len(set(gestures))},
            }
            key = record_key(record)
            if key in index:
                records[index[key]] = record
            else:
                index[key] = len(records)
                records.append(record)
            save_records(out, records)
            bar.update(1)
        bar.close()
    return [records[index[k]] for k in wanted]


# ---------------------------------------------------------------------- table
COLUMNS = (
    ("vision → joints", lambda r: r["ratios"]["vision_to_joints"], "{:.3f}"),
    ("joints → frames", lambda r: r["ratios"]["joints_to_frames"], "{:.3f}"),
    # an unlabelled test file (a recording) has no recognition scores: "n/a"
    ("recognition (vision)", lambda r: r["scores"]["ers_vision"].get("recognition_acc", math.nan), "{:.2f}"),
    ("recognition (joints)", lambda r: r["scores"]["ers_motor"].get("recognition_acc", math.nan), "{:.2f}"),
    ("gesture (vision)", lambda r: r["scores"]["ers_vision"].get("gesture_type_acc", math.nan), "{:.2f}"),
    ("gesture (joints)", lambda r: r["scores"]["ers_motor"].get("gesture_type_acc", math.nan), "{:.2f}"),
    ("updates per step (vision)", lambda r: r["scores"]["ers_vision"].get("ers_iterations", math.nan), "{:.1f}"),
    ("updates per step (joints)", lambda r: r["scores"]["ers_motor"].get("ers_iterations", math.nan), "{:.1f}"),
    ("test time (s)", lambda r: r["seconds"], "{:.0f}"),
)


def spread(values: list[float], fmt: str) -> str:
    """``mean (min–max)`` over the draws, or the value alone for one draw."""
    finite = [v for v in values if v == v]
    if not finite:
        return "n/a"
    mean = sum(finite) / len(finite)
    if len(finite) == 1:
        return fmt.format(mean)
    return f"{fmt.format(mean)} ({fmt.format(min(finite))}–{fmt.format(max(finite))})"


def markdown_table(records: list[dict[str, Any]], with_run: bool = False) -> str:
    """One line per (run, row): each column's mean (min–max) over the draws."""
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for r in records:
        groups.setdefault((r["run"], r["row"]), []).append(r)
    head = (["run"] if with_run else []) + ["ERS", "draws"] + [c[0] for c in COLUMNS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for (run, row), rs in groups.items():
        cells = ([Path(run).as_posix()] if with_run else []) + [row, ",".join(str(r["draw"]) for r in rs)]
        cells += [spread([get(r) for r in rs], fmt) for _, get, fmt in COLUMNS]
        lines.append("| " + " | ".join(cells) + " |")
    if records:
        c = records[0]["chance"]
        lines.append("")
        lines.append(
            f"Split: {records[0]['split']}. Ratios: ERS error / entrainment error on the same draw (below 1: ERS "
            f"recalls the other modality better). Chance: recognition {c['recognition']:.2f}, gesture type "
            f"{c['gesture_type']:.2f}. Mean (min–max) over the draws."
        )
    return "\n".join(lines)


#: The absolute scores behind the ratios: (condition, metric, format), entrainment beside each ERS condition.
CONDITION_COLUMNS = (
    ("ers_vision", "joint_rmse_deg", "{:.2f}°"),
    ("entrain_vision", "joint_rmse_deg", "{:.2f}°"),
    ("ers_vision", "vision_mse", "{:.4f}"),
    ("ers_motor", "vision_mse", "{:.4f}"),
    ("entrain_motor", "vision_mse", "{:.4f}"),
    ("ers_motor", "joint_rmse_deg", "{:.2f}°"),
    ("entrain_vision", "recognition_acc", "{:.2f}"),
    ("entrain_motor", "recognition_acc", "{:.2f}"),
)


def conditions_table(records: list[dict[str, Any]], with_run: bool = False) -> str:
    """One line per (run, row): the four conditions' own scores, mean (min–max) over the draws."""
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for r in records:
        groups.setdefault((r["run"], r["row"]), []).append(r)
    head = (["run"] if with_run else []) + ["ERS"] + [f"{c} {m}" for c, m, _ in CONDITION_COLUMNS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for (run, row), rs in groups.items():
        cells = ([Path(run).as_posix()] if with_run else []) + [row]
        cells += [spread([r["scores"][c].get(m, math.nan) for r in rs], fmt) for c, m, fmt in CONDITION_COLUMNS]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


# ---------------------------------------------------------------------- CLI
def parse(argv: list[str] | None) -> tuple[argparse.Namespace, list[str]]:
    p = ArgumentParser(
        prog="pvmdnn-evaluate",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--run", type=Path, help="a training's log folder (config.yaml, checkpoints/)")
    which.add_argument("--runs", type=Path, nargs="+", help="several trainings: the plain and the full ERS rows")
    p.add_argument("--ckpt", default="best", help="best, last or a checkpoint path (default: best)")
    p.add_argument("--grid", default="ablation", choices=sorted(GRIDS), help="the rows (with --run)")
    p.add_argument("--split", default="test", choices=("test", "val"), help="test (default) or the ERS validation")
    p.add_argument("--draws", default=None, help="comma-separated draws (seeds) of the split (default: all)")
    p.add_argument("--out", type=Path, default=None, help="results file (.json; the table goes beside it as .md)")
    p.add_argument("--rows", nargs="+", default=None, help="score only these rows of the grid (default: all)")
    p.add_argument(
        "--ers_from",
        type=Path,
        default=None,
        help="score with this config's (or run folder's) ERS and recognition layers, not each run's own",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p.parse_known_args(argv)


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    opts, rest = parse(argv)
    draws = None
    if opts.draws:
        try:
            draws = [int(d) for d in opts.draws.split(",")]
        except ValueError as e:
            raise SystemExit(f"--draws {opts.draws}: expected comma-separated integers, e.g. 1,2,3") from e
    if opts.runs:
        if opts.out is None:
            raise SystemExit("--runs needs --out FILE.json (the results of several runs go into one file)")
        runs, grid, out = list(opts.runs), "runs", opts.out
    else:
        runs, grid = [opts.run], opts.grid
        out = opts.out or opts.run / "evaluation" / f"{grid}_{opts.split}.json"
    if opts.ers_from is not None:
        rest = ers_arguments(opts.ers_from) + rest  # later arguments still win
    records = evaluate(
        runs, grid, opts.split, draws, out, opts.ckpt, rest, progress=not opts.no_progress, only=opts.rows
    )
    table = markdown_table(records, with_run=len(runs) > 1)
    table += "\n\nThe scores behind the ratios:\n\n" + conditions_table(records, with_run=len(runs) > 1)
    out.with_suffix(".md").write_text(table + "\n")
    print(table)
    print(f"\nresults: {out}; table: {out.with_suffix('.md')}")
    return records


def run() -> None:
    """Console entry point ``pvmdnn-evaluate``."""
    run_script(main)


if __name__ == "__main__":
    run()

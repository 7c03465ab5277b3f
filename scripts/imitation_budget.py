"""The price of real time: live imitation scores against the ERS time budget per control step.

    python scripts/imitation_budget.py --config RUN/config.yaml --ckpt_path {CKPT,best,last} \
        [--budgets 20 50 100 200 none] [--order ... | --random N] [--seed 0] [--device cpu|cuda] [--out DIR]

Runs the demonstration of ``scripts/imitate.py`` once with the scripted reference and with visual
entrainment, and once with ERS on vision at every budget (``none``: the plain ERS, every
iteration of the model's settings), all in the same scene with the same demonstration. Writes
``budget_table.md`` (a Markdown table: joint RMSE against the reference, its lag, frame error,
recognition, ERS iterations, step time and the real-time factor) and ``budget_table.json`` to
``--out`` (default ``imitation/<run>/budget/``) and prints the table.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's package, installed or not

import torch  # noqa: E402

from datamodules.simulation.primitives import ImitationSimulator  # noqa: E402
from pvmdnn.commands import imitate  # noqa: E402


def budget(text: str) -> float | None:
    """``"50"`` -> 50.0, ``"none"`` -> None (no budget)."""
    if text.lower() in ("none", "inf", "unlimited"):
        return None
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"a budget must be > 0 ms or 'none', got {text}")
    return value


def parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    imitate.add_arguments(p)
    p.add_argument(
        "--budgets",
        nargs="+",
        type=budget,
        default=[20.0, 50.0, 100.0, 200.0, None],
        help="ERS budgets per control step in ms ('none': no budget)",
    )
    return p.parse_args(argv)


def machine(device: torch.device) -> str:
    """A short description of where the timings come from."""
    if device.type == "cuda":
        return f"{torch.cuda.get_device_name(device)} (CUDA), {platform.machine()} host"
    return f"{platform.processor() or platform.machine()} CPU, {torch.get_num_threads()} torch thread(s)"


def markdown(rows: list[dict]) -> str:
    """The budget table: one row per run."""
    head = (
        "| condition | budget (ms) | joints RMSE (°) | lag (steps) | RMSE at lag (°) | frame MSE | recognition "
        "| ERS iterations (median) | step ms (median / p90) | real-time factor |"
    )
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        s = r["scores"]
        lat = s["latency_ms"]["step"]
        it = s["iterations"]["median"] if s["iterations"] else None
        lines.append(
            f"| {imitate.LABELS[r['condition']]} | {r['budget_label']} | {imitate._fmt(s['joint_rmse_deg'])} | "
            f"{s['lag_steps']} | {imitate._fmt(s['lag_rmse_deg'])} | {imitate._fmt(s['vision_mse'], '.4f')} | "
            f"{imitate._fmt(s['recognition_acc'])} | {imitate._fmt(it, 'g')} | "
            f"{imitate._fmt(lat['median'], '.1f')} / {imitate._fmt(lat['p90'], '.1f')} | "
            f"{imitate._fmt(s['real_time_factor'])} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    opts = parse(argv)
    setup = imitate.load_setup(opts)
    setup.ers_config = setup.ers_config.replace(budget_ms=None)  # "none" is no budget at all
    out = imitate.check_out(Path(opts.out) if opts.out else imitate.default_out(setup.config_path) / "budget")
    plan, labels = imitate.demonstration(setup, opts)
    order = imitate.demonstrated_order(labels, setup.names)
    dt = setup.cfg.control_dt
    runs = [("scripted", None), ("entrain", None), *(("ers", b) for b in opts.budgets)]
    print(
        f"imitating {' -> '.join(order)}: {len(labels)} control steps of {dt * 1e3:g} ms; {len(runs)} runs", flush=True
    )
    sim = ImitationSimulator(setup.cfg)
    try:
        episodes = [imitate.run_condition(setup, sim, plan, c, b, progress=not opts.no_progress) for c, b in runs]
    finally:
        sim.close()
    reference = episodes[0]
    rows = []
    for (c, b), ep in zip(runs, episodes, strict=True):
        label = "-" if c != "ers" else ("none" if b is None else f"{b:g}")
        rows.append(
            {
                "condition": c,
                "budget_ms": b,
                "budget_label": label,
                "scores": imitate.score(setup, ep, reference, labels, opts.max_lag),
            }
        )
    table = markdown(rows)
    ers = setup.ers_config
    header = (
        f"Demonstration {' -> '.join(order)} (seed {opts.seed}), {len(labels)} control steps of {dt * 1e3:g} ms; "
        f"ERS on vision with W = {ers.window}, {ers.iterations} iterations, lr {ers.lr}; {machine(setup.device)}. "
        "The scripted row is scored against the demonstrator, the others against the scripted imitation."
    )
    command = "python scripts/imitation_budget.py " + " ".join(sys.argv[1:] if argv is None else argv)
    (out / "budget_table.md").write_text(f"{header}\n\n{table}\n\n`{command}`\n")
    summary = {
        "config": str(setup.config_path),
        "checkpoint": str(setup.ckpt_path),
        "order": order,
        "seed": opts.seed,
        "control_dt": dt,
        "machine": machine(setup.device),
        "ers": {"window": ers.window, "iterations": ers.iterations, "lr": ers.lr},
        "runs": [{k: r[k] for k in ("condition", "budget_ms", "scores")} for r in rows],
    }
    (out / "budget_table.json").write_text(json.dumps(imitate._plain(summary), indent=2) + "\n")
    print(header)
    print(table)
    print(f"wrote {out}/budget_table.md, budget_table.json")
    return summary


if __name__ == "__main__":
    main()

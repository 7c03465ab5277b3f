"""Reproduce the paper's experiments from a trained run and write a report with figures.

    pvmdnn-report --run runs/demo/version_0 [--ckpt_path best|last|PATH] [--out DIR] \
        [--window W --iterations N --lr LR ...] [--steps N] [--fit_seconds S] [LightningCLI overrides]

Writes ``results.md``, ``results.json`` and the figures into ``--out``, by default
``reports/<run name>/`` (``reports/demo/version_0/`` for the run above).

Experiment 1: closed-loop generation from every primitive's learned initial state (vision MSE
per pixel against a mean-frame predictor, joint RMSE), Fig. 2b (generated vs. recorded joints
and frames) and Fig. 2c (PCA of the V_S / P_S initial states with the gesture types' silhouette).
Experiment 2: ERS minimising the visual / proprioceptive error against visual / proprioceptive
entrainment on every ERS test sequence (all batches and draws of the test split, pooled as
``trainer.test`` pools them: :class:`pvmdnn.scoring.TestRows`), with cross-modal recall and
recognition scores; the per-segment and state-distance analyses and the Fig. 3 and Fig. 4
analogues take the first test batch. ERS uses the run's ``model.init_args.ers`` (what
``trainer.test`` scored with) over its ``model.init_args.test_steps``; each ERS flag overrides one
key. Other arguments override the run's config.yaml as on the LightningCLI, e.g.
``--data.init_args.time_jitter 0`` (test sequences without the time warp) or
``--model.init_args.ers.extensions '{motor: {unoptimised_start: neutral}}'``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import sys
import time
from pathlib import Path

import torch

from callbacks.initial_state_pca import initial_state_pca, pca_figure, silhouettes_over_time
from pvmdnn import scoring
from pvmdnn.checkpointing import load_weights
from pvmdnn.cli import PVMDNNCLI, ArgumentParser, find_checkpoint, run_script
from pvmdnn.commands.ers import add_ers_flags, ers_config_from, run_name
from pvmdnn.ers import MODALITIES
from pvmdnn.evaluation import (
    CONDITIONS,
    condition_sums,
    coupling_scores,
    generation_scores,
    intention_ablation,
    recognition_target,
    scores_by_segment,
    segment_start_scores,
    slow_layer_stats,
    state_distances,
    swap_recovery,
)
from pvmdnn.network import SLOW_LAYERS
from pvmdnn.plotting import ers_figure, frame_grid, joint_figure, plt, representation_pca_figure, save_figure
from pvmdnn.pretrained import expand_pretrained


def table(rows: dict[str, dict[str, float]], columns: list[str]) -> str:
    out = ["| | " + " | ".join(columns) + " |", "|---|" + "---|" * len(columns)]
    for name, values in rows.items():
        out.append(f"| {name} | " + " | ".join(f"{values.get(c, float('nan')):.4g}" for c in columns) + " |")
    return "\n".join(out)


def swap_table(rec: dict) -> list[str]:
    """Markdown rows of :func:`swap_recovery`: per swapped pathway, own / source distance of each layer."""
    lines = []
    for name, title in (("P", "proprioceptive"), ("V", "visual")):
        if name not in rec:
            continue
        r = rec[name]
        lines += [
            f"The {title} pathway swapped at t = {r['swap_step']}:",
            "",
            "| layer | " + " | ".join(f"t = {t}" for t in r["steps"]) + " |",
            "|---" * (len(r["steps"]) + 1) + "|",
            *(
                f"| {k} | " + " | ".join(f"{a:.3f} / {b:.3f}" for a, b in zip(r["own"][k], r["source"][k])) + " |"
                for k in r["own"]
            ),
            "| joint RMSE (deg) | " + " | ".join(f"{e:.1f}" for e in r["joint_rmse_deg"]) + " |",
            "",
        ]
    return lines


def replay_lines(r: dict, e2: dict) -> list[str]:
    """The yardsticks of ``replay_scores``: what knowing the true primitive of every step gives."""
    if "replay" not in r:
        return []
    rp, pm = r["replay"]["replay"], r["replay"]["primitive_mean"]
    return [
        "Yardsticks that are told the true primitive of every step (`replay_scores`, not models): *replay* plays",
        "the recorded training sequence of that primitive from the segment's onset at the training tempo, which",
        "is what perfect recognition without tracking the test sequences' time warp reaches; *primitive mean*",
        "predicts its mean frame and mean joints (on the same steps as the table above):",
        "",
        "| yardstick | vision MSE | joint RMSE (deg) |",
        "|---|---|---|",
        f"| replay | {rp['vision_mse']:.4g} | {rp['joint_rmse_deg']:.3g} |",
        f"| primitive mean | {pm['vision_mse']:.4g} | {pm['joint_rmse_deg']:.3g} |",
        "",
        "Half of the entrainment baselines' recall errors, against these: joints "
        f"{e2['entrain_vision']['joint_rmse_deg'] / 2:.3g} (replay {rp['joint_rmse_deg']:.3g}), "
        f"frames {e2['entrain_motor']['vision_mse'] / 2:.4g} (replay {rp['vision_mse']:.4g}).",
        "",
    ]


def segment_lines(r: dict) -> list[str]:
    """Each condition's errors on the 1st, 2nd, ... primitive of the test sequences (``scores_by_segment``)."""
    if "by_segment" not in r:
        return []
    k = max(len(v["joint_rmse_deg"]) for v in r["by_segment"].values())
    head = " | ".join(f"segment {i + 1}" for i in range(k))
    lines = [
        "The same errors on each primitive of the test sequences in turn (`scores_by_segment`; the first starts",
        "from the home posture, as every training primitive does, the later ones mid-run), vision MSE / joint RMSE:",
        "",
        f"| condition | {head} |",
        "|---|" + "---|" * k,
    ]
    for c, v in r["by_segment"].items():
        cells = " | ".join(f"{a:.4g} / {b:.3g}" for a, b in zip(v["vision_mse"], v["joint_rmse_deg"]))
        lines.append(f"| {c} | {cells} |")
    return [*lines, ""]


def segment_start_lines(r: dict) -> list[str]:
    """The later primitives run as fresh test sequences (``segment_start_scores``), beside the whole run's."""
    if "segment_starts" not in r:
        return []
    k = len(r["segment_starts"])
    head = " | ".join(f"segment {i + 2}" for i in range(k))
    lines = [
        "Each later primitive run as a test sequence of its own, from neutral states at the home frame that",
        "starts it (`segment_start_scores`, `--segment_starts`), against the same primitive inside the whole run",
        "(the table above), joint RMSE / vision MSE:",
        "",
        f"| condition | {head} |",
        "|---|" + "---|" * k,
    ]
    for c in r["segment_starts"][0]:
        fresh = [s[c] for s in r["segment_starts"]]
        run = r.get("by_segment", {}).get(c)
        cells = []
        for i, f in enumerate(fresh):
            cell = f"{f['joint_rmse_deg']:.3g}° / {f['vision_mse']:.4g} fresh"
            if run is not None and i + 1 < len(run["joint_rmse_deg"]):
                cell += f" ({run['joint_rmse_deg'][i + 1]:.3g}° / {run['vision_mse'][i + 1]:.4g} in the run)"
            cells.append(cell)
        lines.append(f"| {c} | {' | '.join(cells)} |")
    return [*lines, ""]


def state_distance_lines(r: dict) -> list[str]:
    """How near each condition's states come to the network's own trajectory of the observed primitive."""
    if "state_distances" not in r:
        return []
    layers = list(next(iter(r["state_distances"].values())))
    lines = [
        "Where each condition runs the network (`state_distances`): the RMS distance of a layer's activations",
        "to the network's own closed-loop trajectory of the step's primitive at the same step of it (true), to",
        "the nearest other primitive's (other), and how far apart two primitives' trajectories are there",
        "(spread). True well below spread: the condition follows the network's own trajectory of the observed",
        "primitive; true near spread: its states are as far from it as from another primitive's. Steps are",
        "matched at the training tempo, so on time-warped test sequences true also measures the warp.",
        "",
        "| condition | " + " | ".join(f"{k}: true / other / spread" for k in layers) + " |",
        "|---|" + "---|" * len(layers),
    ]
    for c, v in r["state_distances"].items():
        cells = [f"{v[k]['true']:.3g} / {v[k]['nearest_other']:.3g} / {v[k]['spread']:.3g}" for k in layers]
        lines.append(f"| {c} | {' | '.join(cells)} |")
    return [*lines, ""]


def intention_lines(r: dict, e1: dict) -> list[str]:
    """Markdown of where the intention lives: the silhouette at later steps, and Experiment 1 without a layer's u^0."""
    lines = []
    over = {k: v["silhouette_over_time"] for k, v in r["pca"].items() if "silhouette_over_time" in v}
    if over:
        steps = sorted({t for v in over.values() for t in v})
        lines += [
            "The same silhouette for the states u^t the generation runs through (t = 0: the initial states",
            "above): a layer whose u^0 does not separate the gesture types may take them from another layer.",
            "",
            "| layer | " + " | ".join(f"t = {t}" for t in steps) + " |",
            "|---|" + "---|" * len(steps),
            *(f"| {k} | " + " | ".join(f"{v.get(t, float('nan')):.3f}" for t in steps) + " |" for k, v in over.items()),
            "",
        ]
    if "intention_ablation" in r:
        lines += [
            "Experiment 1 with one layer's learned initial states replaced by their mean over the primitives",
            "(`intention_ablation`): where the scores hardly move, that layer's u^0 does not tell the primitives apart",
            "for the network, which reads the primitive from the other layers.",
            "",
            "| layer averaged | vision MSE | joint RMSE (deg) |",
            "|---|---|---|",
            f"| none | {e1['vision_mse']:.4g} | {e1['joint_rmse_deg']:.3g} |",
            *(
                f"| {k} | {v['vision_mse']:.4g} | {v['joint_rmse_deg']:.3g} |"
                for k, v in r["intention_ablation"].items()
            ),
            "",
        ]
    return lines


def write_markdown(path: Path, r: dict, argv: list[str]) -> None:
    """The report: every number below comes from ``results.json`` of the same command."""
    e1, e2, ers = r["experiment1"], r["experiment2"], r["ers"]
    ratio = e1["vision_mse"] / e1["mean_frame_mse"]
    cols = ["vision_mse", "joint_rmse_deg", "recognition_acc", "gesture_type_acc"]
    fit = f"{r['fit_seconds'] / 60:.1f} min" if r.get("fit_seconds") else "not given"
    lines = [
        "# Results",
        "",
        f"Checkpoint `{r['checkpoint']}` (after {r['epoch']} epochs; fit wall time {fit}).",
        f"Machine: {r['machine']['platform']}, {r['machine']['cpus']} CPUs, torch {r['machine']['torch']}, "
        f"{r['machine']['threads']} thread(s).",
        "",
        "Regenerate this page with:",
        "",
        "```bash",
        "python scripts/report.py " + shlex.join(argv),
        "```",
        "",
        "## Experiment 1: closed-loop generation from the learned initial states",
        "",
        "| vision MSE / pixel | mean-frame predictor MSE | ratio | joint RMSE (deg) |",
        "|---|---|---|---|",
        f"| {e1['vision_mse']:.4g} | {e1['mean_frame_mse']:.4g} | {ratio:.3f} | {e1['joint_rmse_deg']:.3g} |",
        "",
        "![generated joints](fig2b_joints.png)",
        "",
        "![generated frames](fig2b_frames.png)",
        "",
        "The same generation with one pathway neutral (u = v = 0) instead of following its learned",
        "intention: it can only learn which primitive it is from the other pathway, through the lateral",
        "V_S / P_S kernels, as in cross-modal recall. *At t = 0*: the pathway starts neutral, scored over",
        f"the whole sequence. *At t = {int(r['coupling']['reset_step'])}*: the pathway is reset mid-sequence"
        " and must recover the ongoing primitive, or swapped for the same pathway of another primitive and"
        " must switch back, scored from then on (plain generation on the same steps beside them).",
        "",
        "| pathway made neutral | at t = 0 | reset mid-sequence | swapped mid-sequence | plain generation, same steps"
        " |",
        "|---|---|---|---|---|",
        f"| visual: vision MSE | {r['coupling']['vision_mse_visual_neutral']:.4g} "
        f"| {r['coupling']['vision_mse_visual_reset']:.4g} | {r['coupling']['vision_mse_visual_swap']:.4g} "
        f"| {r['coupling']['vision_mse_from_reset']:.4g} |",
        f"| proprioceptive: joint RMSE (deg) | {r['coupling']['joint_rmse_deg_proprio_neutral']:.3g} "
        f"| {r['coupling']['joint_rmse_deg_proprio_reset']:.3g} | {r['coupling']['joint_rmse_deg_proprio_swap']:.3g} "
        f"| {r['coupling']['joint_rmse_deg_from_reset']:.3g} |",
        "",
        "The slow layers during that generation, from the step above on: mean |u| (beyond about 3 the",
        "activation is flat and the layer stops responding to its inputs) and the spread of the activations",
        "across the primitives (0: one state for every primitive, carrying no intention):",
        "",
        "| layer | mean abs u | std across primitives |",
        "|---|---|---|",
        *(
            f"| {k} | {v['mean_abs_u']:.3g} | {v['across_primitive_std']:.3g} |"
            for k, v in r.get("slow_layers", {}).items()
        ),
        "",
        "After a swap, which layers come back to this primitive and which carry on the source's: the mean squared",
        "distance of each layer's activations to plain generation of this primitive / of the swap's source",
        "(`swap_recovery`; 0 / x: back to its own primitive, x / 0: still the source's):",
        "",
        *swap_table(r.get("swap_recovery", {})),
        "PCA of the learned initial states (Fig. 2c); silhouette of the three gesture types in the PC1-PC2 plane:",
        "",
        "| layer | silhouette | explained variance PC1, PC2 |",
        "|---|---|---|",
    ]
    for layer, v in r["pca"].items():
        ev = ", ".join(f"{x:.2f}" for x in v["explained_variance"])
        lines.append(f"| {layer} | {v['silhouette']:.3f} | {ev} |")
    lines += [
        "",
        "![PCA V_S](fig2c_pca_VS.png) ![PCA P_S](fig2c_pca_PS.png)",
        "",
        *intention_lines(r, e1),
        "## Experiment 2: ERS vs. sensory entrainment on the ERS test sequences",
        "",
        f"{ers['test_sequences']} test sequences (every one of the test split, scored as `trainer.test` scores them),"
        f" W={ers['window']}, {ers['iterations']} iterations, lr {ers['lr']}, steps per sequence: "
        f"{ers['steps'] or 'all'}; ERS + entrainment took {ers['seconds'] / 60:.1f} min. The per-segment tables,"
        f" the state distances and the figures take the first test batch ({ers['diagnostic_sequences']} sequences).",
        f"ERS optimises the window initial states of: {ers['layers']}.",
        "Recognition compares the activations of "
        + "; ".join(f"{c}: {'+'.join(v)}" for c, v in r["recognition_layers"].items())
        + " with the training primitives' closed-loop activations (nearest neighbour).",
        "Chance level of recognition: 1/16 = 0.0625 (gesture type: 1/3).",
        "",
        table(e2, cols),
        "",
        "Recognition on the slow layers V_S + P_S for every condition:",
        "",
        table(r["recognition_slow_layers"], ["recognition_acc", "gesture_type_acc"]),
        "",
        "Cross-modal recall: ERS on vision predicts the joints it never sees "
        f"(joint RMSE {e2['ers_vision']['joint_rmse_deg']:.3g} vs. {e2['entrain_vision']['joint_rmse_deg']:.3g} "
        "for visual entrainment); ERS on proprioception imagines the frames "
        f"(vision MSE {e2['ers_motor']['vision_mse']:.4g} vs. {e2['entrain_motor']['vision_mse']:.4g} "
        "for proprioceptive entrainment).",
        "",
        *replay_lines(r, e2),
        *segment_lines(r),
        *segment_start_lines(r),
        *state_distance_lines(r),
        "![ERS vision](fig3_ers_vision.png)",
        "",
        "![ERS motor](fig3_ers_motor.png)",
        "",
        "![PCA during ERS](fig4_ers_vision.png)",
        "",
    ]
    path.write_text("\n".join(lines))


def default_out(run: Path) -> Path:
    """``reports/<run name>/``: ``runs/demo/version_0`` -> ``reports/demo/version_0``."""
    return Path("reports") / run_name(run)


def main(argv: list[str] | None = None) -> dict:
    """Write the report of ``--run``; returns every number of ``results.json``."""
    p = ArgumentParser(
        prog="pvmdnn-report", description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--run", required=True, help="required: a run folder of scripts/fit.py (with config.yaml)")
    p.add_argument(
        "--ckpt_path", "--ckpt", dest="ckpt", default="best", help="'best' (default), 'last' or a checkpoint file"
    )
    p.add_argument(
        "--out", default=None, help="output folder (default: reports/<run name>/, e.g. reports/demo/version_0/)"
    )
    p.add_argument(
        "--steps",
        type=int,
        default=None,
        help="ERS steps per test sequence (default: the run's model.init_args.test_steps)",
    )
    p.add_argument("--fit_seconds", type=float, default=None, help="wall time of the fit, for the report")
    p.add_argument(
        "--segment_starts",
        action="store_true",
        help="also run each later primitive of the test sequences as a fresh sequence (costs about 3/4 more ERS)",
    )
    p.add_argument("--pretrained", help="a shipped trained network by name (e.g. quick), instead of --run")
    add_ers_flags(p)
    opts, overrides = p.parse_known_args(expand_pretrained(list(argv or []), run_flag=True))
    run_dir = Path(opts.run)
    if not (run_dir / "config.yaml").is_file():
        raise FileNotFoundError(f"--run {run_dir}: no config.yaml there (expected a run folder of scripts/fit.py)")
    ckpt = find_checkpoint(opts.ckpt, [run_dir])
    out = Path(opts.out) if opts.out else default_out(run_dir)
    base = ["--config", str(run_dir / "config.yaml"), "--ckpt_path", str(ckpt)]
    cli = PVMDNNCLI(args=[*base, *overrides], command="report", no_logger=True)  # overrides after the run's config
    model, dm = cli.model, cli.datamodule
    config = ers_config_from(model.ers_config, opts)  # the run's ERS settings, the flags' keys replaced
    ers_steps = opts.steps or model.test_steps
    dm.prepare_data()
    dm.setup("test")  # the test file, checked before anything is computed
    state = load_weights(model, ckpt)
    model.eval()
    out.mkdir(parents=True, exist_ok=True)
    net, codec = model.network, model.codec
    info = dm.sequence_info
    results: dict = {"checkpoint": str(ckpt), "epoch": int(state["epoch"]) + 1}

    # ---------------------------------------------------------------- Experiment 1
    train = dm.training_batch()
    gen, rollout = generation_scores(net, codec, train, record=("VS", "PS", "PF"))
    results["experiment1"] = gen
    results["coupling"] = coupling_scores(net, codec, train)
    results["slow_layers"] = slow_layer_stats(rollout, start=(train["vision"].shape[1] - 1) // 4)
    t_r, last = int(results["coupling"]["reset_step"]), train["vision"].shape[1] - 2
    at = sorted({t for t in (t_r - 1, t_r, t_r + 2, t_r + 5, t_r + 10, t_r + 20, t_r + 40, last) if t <= last})
    results["swap_recovery"] = swap_recovery(net, codec, train, swap_step=t_r, at=at)
    sel = list(range(0, len(info["names"]), max(1, len(info["names"]) // 4)))[:4]
    names = [info["names"][i] for i in sel]
    save_figure(
        joint_figure(train["joints"][sel, 1:], codec.decode(rollout.motor[sel]), names),
        out / "fig2b_joints.png",
        dpi=110,
    )
    grid = frame_grid(train["vision"][sel, 1:], rollout.vision[sel], num_frames=10)[0].numpy()
    fig = plt.figure(figsize=(10, 1.2 * 2 * len(sel)))
    plt.imshow(grid, cmap="gray", vmin=0, vmax=1)
    plt.axis("off")
    plt.title(
        "recorded (upper) vs. generated in closed loop (lower) rows: " + ", ".join(info["names"][i] for i in sel),
        fontsize=8,
    )
    save_figure(fig, out / "fig2b_frames.png", dpi=110, bbox_inches="tight")
    results["pca"] = {}
    steps = [0, 1, 2, 5, 10, 20, 40, train["vision"].shape[1] - 1]  # silhouettes over the generation
    for layer in ("VS", "PS"):
        states = net.initial_states[layer].detach()[: len(info["names"])].flatten(1).double().numpy()
        pca = initial_state_pca(states, info["gesture"])
        results["pca"][layer] = {
            "silhouette": pca["silhouette"],
            "explained_variance": [float(x) for x in pca["explained_variance"]],
        }
        fig = pca_figure(pca, info["names"], info["gesture"], f"initial states of {layer}")
        save_figure(fig, out / f"fig2c_pca_{layer}.png", dpi=110)
        internal = rollout.internal[layer][: len(info["names"])].flatten(2).double().numpy()  # (N, T, F)
        results["pca"][layer]["silhouette_over_time"] = silhouettes_over_time(states, internal, info["gesture"], steps)
    results["intention_ablation"] = intention_ablation(net, codec, train)

    # ---------------------------------------------------------------- Experiment 2
    # every test sequence (all batches, all draws), pooled as trainer.test pools them (scoring.TestRows);
    # the per-segment, state-distance and segment-start analyses and the figures take the first test batch
    recognition, subspace = scoring.ers_references(net, train, info["gesture"], config, model.recognition_layers)
    slow = recognition_target(net, train, info["gesture"], SLOW_LAYERS)
    rows = scoring.TestRows({k: train[k] for k in ("vision", "joints")}, ers_steps, recognition, config.window)
    slow_rows = scoring.TestRows()  # recognition on V_S + P_S for every condition
    test = res = None
    start = time.perf_counter()
    for i, batch in enumerate(dm.test_dataloader()):

        def progress(t: int, total: int, err: torch.Tensor, i: int = i) -> None:
            if t % 20 == 0 or t == total - 1:
                print(f"  test batch {i}: ERS step {t + 1}/{total}, {time.perf_counter() - start:.0f} s", flush=True)

        sums, results_i = scoring.ers_results(
            net, codec, batch, config, list(CONDITIONS), ers_steps, recognition, subspace, progress,
            record=("VS", "PS", "PF"),
        )  # fmt: skip
        index = [int(j) for j in batch["index"]] if "index" in batch else None
        for note in rows.add(batch, sums, index):
            print(note, flush=True)
        slow_sums = {c: condition_sums(results_i[c], batch, codec, slow, config.window) for c in CONDITIONS}
        slow_rows.add(batch, slow_sums, index)
        if test is None:
            test, res = batch, results_i
    if test is None:
        raise ValueError(f"--run {run_dir}: the run's test split holds no sequence (data.init_args.num_test_sequences)")
    pooled = scoring.TestRows.scores(rows.rows)
    scores = {c: pooled[c] for c in CONDITIONS}
    results["experiment2"] = scores
    results["by_segment"] = {c: scores_by_segment(res[c], test, codec) for c in CONDITIONS}
    if "replay" in pooled:  # over the test sequences labelled at every step
        results["replay"] = {name: pooled[name] for name in ("replay", "primitive_mean")}
    if bool((test["labels"] >= 0).all()):  # the distances need the primitive of every step
        results["state_distances"] = {
            c: state_distances(rollout.activations, res[c].activations, test["labels"], config.window)
            for c in CONDITIONS
        }
    if opts.segment_starts:
        print("each later primitive as a fresh test sequence:", flush=True)
        results["segment_starts"] = segment_start_scores(net, codec, test, config, list(CONDITIONS), subspace=subspace)
    results["recognition_layers"] = {c: list(recognition[c].reference.layers) for c in CONDITIONS}
    slow_scores = scoring.TestRows.scores(slow_rows.rows)
    results["recognition_slow_layers"] = {
        c: {k: v for k, v in slow_scores[c].items() if k in ("recognition_acc", "gesture_type_acc")} for c in CONDITIONS
    }
    results["ers"] = {
        "window": config.window,
        "iterations": config.iterations,
        "lr": config.lr,
        "layers": {m: list(config.layers_for(m)) for m in MODALITIES},  # as each condition resolves them
        "extensions": config.extensions_mapping(),
        "steps": ers_steps,
        "seconds": time.perf_counter() - start,
        "test_sequences": len({index for index, _ in rows.rows}),
        "diagnostic_sequences": int(test["vision"].shape[0]),
    }
    one = {k: v[:1] for k, v in test.items()}
    for condition in ("ers_vision", "ers_motor"):
        r = res[condition].select(slice(0, 1))
        err = (r.vision_error if condition == "ers_vision" else r.motor_error)[0].numpy()
        save_figure(
            ers_figure(one, r, codec, err, f"{condition} on test sequence 0"), out / f"fig3_{condition}.png", dpi=100
        )
    fig = representation_pca_figure(
        rollout.activations,
        res["ers_vision"].select(slice(0, 1)).activations,
        info["names"],
        one["labels"][0].numpy(),
        "visual PE minimisation",
    )
    save_figure(fig, out / "fig4_ers_vision.png", dpi=100)

    results["machine"] = {
        "platform": platform.platform(),
        "processor": platform.processor(),
        "cpus": os.cpu_count(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
    }
    results["fit_seconds"] = opts.fit_seconds
    (out / "results.json").write_text(json.dumps(results, indent=2))
    write_markdown(out / "results.md", results, argv if argv is not None else sys.argv[1:])
    print(table(scores, ["vision_mse", "joint_rmse_deg", "recognition_acc", "gesture_type_acc"]))
    print(
        f"Experiment 1: vision MSE {gen['vision_mse']:.4g} (mean-frame predictor {gen['mean_frame_mse']:.4g}), "
        f"joint RMSE {gen['joint_rmse_deg']:.3g} deg"
    )
    print(f"wrote {out}/results.md, results.json and the figures")
    return results


def run() -> None:
    """Console entry point ``pvmdnn-report``."""
    run_script(main)


if __name__ == "__main__":
    run()

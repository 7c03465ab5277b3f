"""Convergence-aware ERS on a trained run: mean iterations and scores against the fixed-iteration ERS.

    python scripts/ers_convergence.py --run RUN_DIR [--ckpt best|last|PATH] [--window 10] [--iterations 50] \
        [--stop_improvement 0.01 0.05] [--stop_error ...] [--stop_patience 5] [--keep_moments both] \
        [--steps N] [--repeats R] [--out FILE.json] [other LightningCLI overrides, e.g. --data.init_args.data_dir DIR]

Runs Experiment 2's ERS conditions on the run's test sequences (its own ERS settings, with the window,
iterations and criteria from the command line), once with the fixed ``iterations`` and once per criterion,
each with Adam's moments reset at every step and kept across steps (``ers.extensions.keep_moments``), and prints per
setting the mean Adam updates per time step, the recall scores (joint RMSE from vision, frame MSE from the
joints), recognition and the wall time. Entrainment is run once, as the baseline of the scores. With
``--repeats R`` every setting is timed R times, interleaved (the order reversed every other round, so that
the machine's load drifting affects all alike), and the median is reported.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from pvmdnn.checkpointing import load_weights  # noqa: E402
from pvmdnn.cli import PVMDNNCLI, UsageError, find_checkpoint, run_script  # noqa: E402
from pvmdnn.evaluation import ers_subspace, experiment2_scores, outside_inference_mode, recognition_targets  # noqa: E402


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", required=True, help="a run folder of scripts/fit.py (with config.yaml, checkpoints/)")
    p.add_argument("--ckpt", default="best", help="best, last or a checkpoint path")
    p.add_argument("--window", type=int, default=None, help="W (default: the run's)")
    p.add_argument("--iterations", type=int, default=50, help="the fixed count, and the criteria's most")
    p.add_argument("--stop_improvement", type=float, nargs="*", default=[0.01, 0.05])
    p.add_argument("--stop_error", type=float, nargs="*", default=[])
    p.add_argument("--stop_patience", type=int, default=5)
    p.add_argument("--keep_moments", choices=["both", "false", "true"], default="both")
    p.add_argument("--steps", type=int, default=None, help="ERS time steps per sequence (default: all)")
    p.add_argument("--repeats", type=int, default=1, help="time every setting this often, interleaved (median)")
    p.add_argument("--out", default=None, help="write the results as JSON here")
    opts, overrides = p.parse_known_args(argv)
    if opts.repeats < 1:
        raise UsageError(f"--repeats must be at least 1, got {opts.repeats}")
    run = Path(opts.run)
    base = ["--config", str(run / "config.yaml"), "--test_after_fit", "false", "--trainer.logger", "false"]
    cli = PVMDNNCLI(args=[*base, *overrides])
    load_weights(cli.model, find_checkpoint(opts.ckpt, [run], flag="--ckpt"))
    model, dm = cli.model.eval(), cli.datamodule
    net, codec = model.network, model.codec
    train = outside_inference_mode(dm.training_batch())
    dm.setup("test")
    test = outside_inference_mode(next(iter(dm.test_dataloader())))
    targets = recognition_targets(net, train, dm.sequence_info["gesture"], model.recognition_layers)
    config = dataclasses.replace(
        model.ers_config, iterations=opts.iterations, window=opts.window or model.ers_config.window
    )
    subspace = ers_subspace(net, train, config)
    baseline, _ = experiment2_scores(
        net, codec, test, config, targets, ["entrain_vision", "entrain_motor"], opts.steps, subspace=subspace
    )
    off = {"stop_improvement": 0.0, "stop_error": 0.0}  # the run's own criterion, if any, is replaced
    criteria = [("fixed", off)]
    criteria += [(f"improvement {x:g}", {**off, "stop_improvement": x}) for x in opts.stop_improvement]
    criteria += [(f"error {x:g}", {**off, "stop_error": x}) for x in opts.stop_error]
    moments = {"both": [False, True], "false": [False], "true": [True]}[opts.keep_moments]
    settings = [
        (name, keep, config.replace(keep_moments=keep, stop_patience=opts.stop_patience, **kw))
        for name, kw in criteria
        for keep in moments
    ]
    header = (
        f"{'criterion':<20}{'keep_moments':>13}{'iters vision':>14}{'iters motor':>13}"
        f"{'joints° (V)':>13}{'frames (P)':>12}{'recog V':>9}{'recog P':>9}{'seconds':>9}"
    )
    print(
        f"W = {config.window}, at most {config.iterations} iterations, patience {opts.stop_patience}; "
        f"entrainment: joints° {baseline['entrain_vision']['joint_rmse_deg']:.3f}, "
        f"frames {baseline['entrain_motor']['vision_mse']:.4f}"
    )
    times: dict[int, list[float]] = {i: [] for i in range(len(settings))}
    scored: dict[int, dict] = {}
    for r in range(opts.repeats):  # interleaved, the order reversed every other round: load drifts cancel
        order = range(len(settings)) if r % 2 == 0 else reversed(range(len(settings)))
        for i in order:
            start = time.perf_counter()
            with torch.inference_mode(False):
                scores, _ = experiment2_scores(
                    net,
                    codec,
                    test,
                    settings[i][2],
                    targets,
                    ["ers_vision", "ers_motor"],
                    opts.steps,
                    subspace=subspace,
                )
            times[i].append(time.perf_counter() - start)
            scored[i] = scores
    print(header)
    rows = []
    for i, (name, keep, _) in enumerate(settings):
        scores, seconds = scored[i], statistics.median(times[i])
        v, m = scores["ers_vision"], scores["ers_motor"]
        rows.append({"criterion": name, "keep_moments": keep, "seconds": seconds, "times": times[i], "scores": scores})
        print(
            f"{name:<20}{str(keep):>13}{v['ers_iterations']:>14.2f}{m['ers_iterations']:>13.2f}"
            f"{v['joint_rmse_deg']:>13.3f}{m['vision_mse']:>12.4f}{v['recognition_acc']:>9.3f}"
            f"{m['recognition_acc']:>9.3f}{seconds:>9.1f}",
            flush=True,
        )
    result = {"window": config.window, "iterations": config.iterations, "baseline": baseline, "rows": rows}
    if opts.out:
        Path(opts.out).write_text(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    run_script(main)

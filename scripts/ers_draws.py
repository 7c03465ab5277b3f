"""Experiment 1 and Experiment 2 of a trained model over several ERS test files (draws), with spreads.

``python scripts/ers_draws.py --config RUN/config.yaml --ckpt_path RUN/checkpoints/last.ckpt
--tests ers/ers_seed1.npz ers/ers_seed2.npz ers/ers_seed3.npz --window 20 --iterations 10 --steps 160``

Prints, for each file and as mean ± standard deviation over the files, ``vision_mse`` and
``joint_rmse_deg`` (and recognition where the files have ``labels``) of ERS on vision, ERS on the joints
and the two entrainment baselines, beside the yardsticks ``primitive_mean`` and ``replay`` (see
:func:`pvmdnn.evaluation.replay_scores`; labelled files only) and ``own_mean_frame`` (the scored frames'
own mean frame at every step), and Experiment 1 on the training sequences. ``--layers`` takes
the per-condition layers (``ers.extensions.<condition>.layers``) as a YAML/JSON mapping (e.g.
``'{vision: [VF, VM, VS, PS], motor: [PF, PM, PS, VS]}'``) for the paper's ERS; ``--ers run`` scores
the run's own ERS settings instead (``model.ers`` with its extensions, and its ``recognition_layers``),
as ``trainer.test`` does, with ``--window`` / ``--iterations`` / ``--lr`` replacing the run's where given.
Other ``--key value`` arguments go to the CLI (e.g. ``--data.init_args.codec_width``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from datamodules.sequence_datamodule import SequenceDataset  # noqa: E402
from pvmdnn.checkpointing import load_weights  # noqa: E402
from pvmdnn.cli import PVMDNNCLI  # noqa: E402
from pvmdnn.ers import MODALITIES, ERSConfig  # noqa: E402
from pvmdnn.evaluation import (  # noqa: E402
    condition_sums,
    experiment2_scores,
    generation_scores,
    replay_scores,
    scores_from_sums,
)
from pvmdnn.network import SLOW_LAYERS  # noqa: E402
from pvmdnn.scoring import ers_references  # noqa: E402


def parse(argv: list[str] | None) -> tuple[argparse.Namespace, list[str]]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tests", nargs="+", required=True, help="ERS test .npz files (one draw each)")
    p.add_argument("--ers", choices=("paper", "run"), default="paper", help="the paper's ERS or the run's own")
    p.add_argument("--window", type=int, default=None, help="W (default: the paper's 30, or the run's)")
    p.add_argument("--iterations", type=int, default=None, help="per step (default: the paper's 50, or the run's)")
    p.add_argument("--lr", type=float, default=None, help="ERS Adam lr (default: the paper's 0.1, or the run's)")
    p.add_argument("--steps", type=int, default=None, help="ERS steps per sequence (default: all)")
    p.add_argument("--layers", type=yaml.safe_load, default=None, help="condition -> layers (YAML)")
    p.add_argument("--out", default=None, help="write the scores as JSON here")
    return p.parse_known_args(argv)


def spread(values: list[float]) -> tuple[float, float]:
    """(mean, sample standard deviation) of finite values (std 0 for one value)."""
    v = [x for x in values if math.isfinite(x)]
    if not v:
        return math.nan, math.nan
    m = sum(v) / len(v)
    s = math.sqrt(sum((x - m) ** 2 for x in v) / (len(v) - 1)) if len(v) > 1 else 0.0
    return m, s


def main(argv: list[str] | None = None) -> dict:
    opts, rest = parse(argv)
    cli = PVMDNNCLI(args=rest + ["--test_after_fit", "false"], save_config_callback=None)
    if cli.config.get("ckpt_path") is None:
        raise SystemExit("scripts/ers_draws.py needs --ckpt_path")
    load_weights(cli.model, cli.config["ckpt_path"])
    model, dm = cli.model.eval(), cli.datamodule
    net, codec = model.network, dm.codec  # the data's codec (fitted where the file has none)
    if opts.ers == "run":
        if opts.layers:
            raise SystemExit("--layers sets the paper's ERS layers; with --ers run the run's own are used")
        base, layers = model.ers_config, model.recognition_layers
    else:
        extra = {m: {"layers": list(v)} for m, v in opts.layers.items()} if opts.layers else None
        base, layers = ERSConfig(extensions=extra), list(SLOW_LAYERS)
    given = {"window": opts.window, "iterations": opts.iterations, "lr": opts.lr}
    config = base.replace(**{k: v for k, v in given.items() if v is not None})
    train = dm.training_batch()
    exp1, _ = generation_scores(net, codec, train)
    targets, subspace = ers_references(net, train, dm.sequence_info["gesture"], config, layers)
    # every file's sequences in one batch (ERS treats batch elements independently; one batch is far
    # cheaper than one run per file), then scored file by file
    batches = [SequenceDataset(dm._load_like_train(path), codec).as_batch() for path in opts.tests]
    lengths = {b["vision"].shape[1] for b in batches}
    if len(lengths) > 1:
        raise SystemExit(f"--tests: the files have sequences of different lengths {sorted(lengths)}")
    batch = {k: torch.cat([b[k] for b in batches]) for k in batches[0]}
    start = time.perf_counter()
    _, results = experiment2_scores(net, codec, batch, config, targets, steps=opts.steps, subspace=subspace)
    print(f"{len(opts.tests)} files, {batch['vision'].shape[0]} sequences: {time.perf_counter() - start:.0f} s")
    per_file: dict[str, dict] = {}
    labelled = [p for p, b in zip(opts.tests, batches, strict=True) if bool((b["labels"] >= 0).all())]
    first = 0
    for path, one in zip(opts.tests, batches, strict=True):
        part = slice(first, first + one["vision"].shape[0])
        first = part.stop
        scores = {
            c: scores_from_sums(condition_sums(r.select(part), one, codec, targets.get(c), config.window))
            for c, r in results.items()
        }
        if bool((one["labels"] >= 0).all()):
            scores.update(replay_scores({k: train[k] for k in ("vision", "joints")}, one, opts.steps))
        n = min(opts.steps or one["vision"].shape[1] - 1, one["vision"].shape[1] - 1)
        seen = one["vision"][:, 1 : n + 1]  # a yardstick told the scored frames' own mean frame
        scores["own_mean_frame"] = {"vision_mse": float((seen - seen.mean(1, keepdim=True)).pow(2).mean())}
        per_file[path] = scores
        print(path)
        for c, m in scores.items():
            print(f"  {c:<16}" + "  ".join(f"{k} {v:.4f}" for k, v in m.items()))
    summary: dict[str, dict] = {}
    pooled = labelled or opts.tests  # the summary pools the labelled draws (an --apart file is listed alone)
    for c in per_file[pooled[0]]:
        keys = per_file[pooled[0]][c]
        summary[c] = {k: spread([per_file[p][c][k] for p in pooled]) for k in keys}
    print(
        f"Experiment 1: vision_mse {exp1['vision_mse']:.4f} (mean frame {exp1['mean_frame_mse']:.4f}), "
        f"joint_rmse_deg {exp1['joint_rmse_deg']:.2f}"
    )
    print(
        f"over {len(pooled)} draws, W={config.window}, {config.iterations} iterations, lr {config.lr}, "
        f"steps {opts.steps}, layers {dict((m, config.layers_for(m)) for m in MODALITIES)}, ers {opts.ers}:"
    )
    for c, m in summary.items():
        print(f"  {c:<16}" + "  ".join(f"{k} {mu:.4f} ± {sd:.4f}" for k, (mu, sd) in m.items()))
    out = {"experiment1": exp1, "per_file": per_file, "summary": summary, "argv": argv or sys.argv[1:]}
    if opts.out:
        Path(opts.out).write_text(json.dumps(out, indent=2, default=str))
    return out


if __name__ == "__main__":
    torch.set_num_threads(1)
    main()

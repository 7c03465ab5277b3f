"""Why recall of the other modality fails: the loss balance in training and the gradients ERS sees.

``python scripts/recorded_diagnostics.py --config RUN/config.yaml --ckpt_path RUN/checkpoints/last.ckpt
--test ers/ers_seed0.npz [--window 20]``

Prints (1) how the training sequences' decoded joints correlate (do the joints ever move apart?),
(2) the norms of the gradients of E_V and of E_P (Eq. (6)-(7), summed as the paper does) with respect to
each group of weights, the lateral kernels among them: which error trains what, and (3) for the first
ERS window of a test sequence (from the neutral state, as ERS starts), the root-mean-square gradient
per unit of E_V and of E_P with respect to each layer's window initial state U_0. Adam divides every
unit's step by its own gradient scale, so a layer whose gradient is a thousand times smaller still moves
by about the learning rate per iteration.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from datamodules.sequence_datamodule import SequenceDataset  # noqa: E402
from pvmdnn.checkpointing import load_weights  # noqa: E402
from pvmdnn.cli import PVMDNNCLI  # noqa: E402
from pvmdnn.network import LAYERS, prediction_errors  # noqa: E402

GROUPS = {
    "visual pathway": "network.visual.",
    "proprioceptive pathway": "network.proprio.",
    "lateral P_S -> V_S (k_p2v)": "network.k_p2v",
    "lateral V_S -> P_S (k_v2p)": "network.k_v2p",
    "initial states": "network.initial_states.",
}


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--test", required=True)
    p.add_argument("--window", type=int, default=20)
    opts, rest = p.parse_known_args(argv)
    cli = PVMDNNCLI(args=rest + ["--test_after_fit", "false"], save_config_callback=None)
    load_weights(cli.model, cli.config["ckpt_path"])
    model, dm = cli.model, cli.datamodule
    net, codec = model.network, dm.codec
    out: dict = {}
    train = dm.training_batch()
    j = train["joints"].numpy()
    if j.shape[-1] >= 2:
        out["joint_correlation"] = float(np.corrcoef(j[..., 0].ravel(), j[..., 1].ravel())[0, 1])
        print(f"training joints 0 and 1: correlation {out['joint_correlation']:.4f}")
    # (2) which error trains which weights
    rollout = net.rollout(
        net.learned_initial_internal(train["idxd"]),
        train["vision"].shape[1] - 1,
        "closed",
        train["vision"],
        train["motor"],
    )
    e_v, e_p = prediction_errors(rollout, train["vision"][:, 1:], train["motor"][:, 1:])
    params = dict(model.named_parameters())
    grads = {}
    for name, e in (("E_V", e_v.mean()), ("E_P", e_p.mean())):
        g = torch.autograd.grad(e, list(params.values()), retain_graph=True, allow_unused=True)
        grads[name] = dict(zip(params, g, strict=True))
    print(f"training loss per sequence: E_V {e_v.mean().item():.1f}, E_P {e_p.mean().item():.2f}")
    out["weights"] = {}
    for label, prefix in GROUPS.items():
        norms = {}
        for name in ("E_V", "E_P"):
            sq = sum(float(g.pow(2).sum()) for n, g in grads[name].items() if n.startswith(prefix) and g is not None)
            norms[name] = sq**0.5
        out["weights"][label] = norms
        ratio = norms["E_V"] / max(norms["E_P"], 1e-30)
        print(f"  |dE_V| / |dE_P| on {label:<28} {ratio:10.1f}   ({norms['E_V']:.3g} / {norms['E_P']:.3g})")
    # (3) the gradients of the first ERS window with respect to U_0
    test = SequenceDataset(dm._load_like_train(opts.test), codec).as_batch()
    n = opts.window
    u0 = {k: x.requires_grad_(True) for k, x in net.neutral_initial_internal(1).items()}
    win = net.rollout(u0, n, "closed", test["vision"][:1], test["motor"][:1])
    w_v, w_p = prediction_errors(win, test["vision"][:1, 1 : n + 1], test["motor"][:1, 1 : n + 1])
    out["ers_gradients"] = {}
    for name, e in (("E_V", w_v.sum()), ("E_P", w_p.sum())):
        g = torch.autograd.grad(e, [u0[k] for k in LAYERS], retain_graph=True)
        rms = {k: float(x.pow(2).mean().sqrt()) for k, x in zip(LAYERS, g, strict=True)}
        out["ers_gradients"][name] = rms
        print(
            f"first ERS window (W = {n}), RMS gradient of {name} per unit of U_0: "
            + ", ".join(f"{k} {v:.2e}" for k, v in rms.items())
        )
    return out


if __name__ == "__main__":
    torch.set_num_threads(1)
    main()

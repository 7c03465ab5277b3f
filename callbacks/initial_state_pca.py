"""PCA of the slow layers' learned initial states, one point per primitive (the paper's Fig. 2c)."""

from __future__ import annotations

import lightning as L
import numpy as np
from lightning.pytorch.utilities import rank_zero_info
from matplotlib.figure import Figure

from callbacks._common import check_period, due, figure_writers


def initial_state_pca(states: np.ndarray, gestures: list[str]) -> dict:
    """PCA (2 components) of (N, F) initial states; silhouette of the gesture types in PC space.

    Returns ``points`` (N, 2), ``explained_variance`` (2,) ratios (0 when all states are equal) and
    ``silhouette`` (NaN when it is undefined: fewer than 2 types, or a type per point).
    """
    from sklearn.decomposition import PCA
    from sklearn.metrics import silhouette_score

    n = states.shape[0]
    if not float(states.var(0).sum()) > 0:  # every state alike (e.g. the neutral u^0 before training)
        return {"points": np.zeros((n, 2)), "explained_variance": np.zeros(2), "silhouette": float("nan")}
    k = min(2, n, states.shape[1])
    pca = PCA(n_components=k)
    points = pca.fit_transform(states)
    if k < 2:
        points = np.pad(points, ((0, 0), (0, 2 - k)))
    ratio = np.pad(pca.explained_variance_ratio_, (0, 2 - k))
    types = sorted(set(gestures))
    sil = float("nan")
    if 2 <= len(types) < n and np.ptp(points, axis=0).max() > 0:
        sil = float(silhouette_score(points, [types.index(g) for g in gestures]))
    return {"points": points, "explained_variance": ratio, "silhouette": sil}


def silhouettes_over_time(
    initial: np.ndarray, internal: np.ndarray, gestures: list[str], steps: list[int]
) -> dict[int, float]:
    """The silhouette of :func:`initial_state_pca` at later steps of a generation: where the gesture type lives.

    Args:
        initial: (N, F) the learned u^0 of one layer, one row per primitive.
        internal: (N, T, F) that layer's u^1..u^T in the closed-loop generation from them.
        gestures: the gesture type of each primitive.
        steps: the steps t to score (0: ``initial``; t >= 1: u^t = ``internal[:, t - 1]``); steps past T are
            left out.

    Returns:
        t -> silhouette of the gesture types in the PC1-PC2 plane of the primitives' u^t.
    """
    out = {}
    for t in steps:
        if not 0 <= t <= internal.shape[1]:
            continue
        states = initial if t == 0 else internal[:, t - 1]
        out[int(t)] = initial_state_pca(states, gestures)["silhouette"]
    return out


def pca_figure(result: dict, names: list[str], gestures: list[str], title: str) -> Figure:
    fig = Figure(figsize=(4.5, 4))
    ax = fig.subplots()
    types = sorted(set(gestures))
    pts = result["points"]
    for i, g in enumerate(types):
        sel = [j for j, x in enumerate(gestures) if x == g]
        ax.scatter(pts[sel, 0], pts[sel, 1], color=f"C{i}", label=g)
    for j, name in enumerate(names):
        ax.annotate(name, pts[j], fontsize=6, xytext=(2, 2), textcoords="offset points")
    ev = result["explained_variance"]
    ax.set_xlabel(f"PC1 ({ev[0]:.0%})")
    ax.set_ylabel(f"PC2 ({ev[1]:.0%})")
    sil = result["silhouette"]
    ax.set_title(f"{title}  silhouette {sil:.2f}" if np.isfinite(sil) else title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


class InitialStatePCA(L.Callback):
    """scikit-learn PCA of the learned u^0 of V_S and of P_S, coloured by gesture type.

    Logs ``val/pca/<layer>/explained_variance_pc1``, ``.../explained_variance_pc2`` and
    ``.../silhouette`` (gesture types in the PC1-PC2 plane) as scalars, and a scatter figure with
    primitive names to every logger that takes figures. The silhouette is left out (not logged as
    NaN) where it is undefined: fewer than 3 training sequences, or a single gesture type (a file
    without ``gesture``); the first such epoch logs one line saying why.

    Args:
        every_n_epochs: Run on every n-th validation epoch.
        layers: Layers whose initial states are analysed.
    """

    def __init__(self, every_n_epochs: int = 1, layers: tuple[str, ...] = ("VS", "PS")) -> None:
        self.every_n_epochs = check_period("InitialStatePCA", every_n_epochs)
        self.layers = tuple(layers)
        self._told = False

    def on_validation_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not due(trainer, self.every_n_epochs):
            return
        info = trainer.datamodule.sequence_info
        n = len(info["names"])
        for layer in self.layers:
            states = pl_module.network.initial_states[layer].detach()[:n].flatten(1).cpu().double().numpy()
            result = initial_state_pca(states, info["gesture"])
            ev = result["explained_variance"]
            pl_module.log(f"val/pca/{layer}/explained_variance_pc1", float(ev[0]), sync_dist=True)
            pl_module.log(f"val/pca/{layer}/explained_variance_pc2", float(ev[1]), sync_dist=True)
            if np.isfinite(result["silhouette"]):
                pl_module.log(f"val/pca/{layer}/silhouette", result["silhouette"], sync_dist=True)
            elif not self._told:
                self._told = True
                types = len(set(info["gesture"]))
                rank_zero_info(
                    f"InitialStatePCA: no silhouette ({n} training sequences, {types} gesture type(s): it needs "
                    "at least 3 sequences of at least 2 types); explained variance only"
                )
            if trainer.is_global_zero:
                for writer in figure_writers(trainer):
                    fig = pca_figure(result, info["names"], info["gesture"], f"initial states of {layer}")
                    writer.add_figure(f"val/pca/{layer}", fig, trainer.global_step)

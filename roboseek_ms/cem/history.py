"""CEM's history on disk: the per-iteration record as JSON (one writer, one reader) and a plot of
the attention space shrinking onto the elites (PNG)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch

from roboseek_ms.cem.optimizer import CEMResult
from roboseek_ms.keypoints.attention import GaussianSpace
from roboseek_ms.utils.io import save_atomic

def _write_text(path: str, text: str) -> None:
    with open(path, "w") as f:
        f.write(text)


def save_history(result: CEMResult, path_json: str | os.PathLike) -> Path:
    """The result and its per-iteration history as JSON, written atomically."""
    text = json.dumps(result.to_dict(), indent=2, allow_nan=False)
    save_atomic(lambda tmp: _write_text(tmp, text), path_json)
    return Path(path_json)


def load_history(path_json: str | os.PathLike) -> CEMResult:
    return CEMResult.from_dict(json.loads(Path(path_json).read_text()))


def _dim_labels(d: int) -> list[str]:
    names = ["x", "y", "z", "rx", "ry", "rz"]
    return names[:d] if d in (3, 6) else [f"d{i}" for i in range(d)]


def plot_history(result: CEMResult, path_png: str | os.PathLike) -> Path:
    """Three panels: (a) returns per iteration (mean over candidates, elite mean, iteration best),
    (b) ||Sigma||_F per iteration (log axis, iteration 0 is the prior) with eps, (c) the mean's
    trajectory per dimension as the offset from the prior mean, with a +-1 std band. Agg backend, no
    pyplot state; written atomically."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    h = result.history
    its = [r["iteration"] for r in h]
    fig = Figure(figsize=(15, 4.2), dpi=100)
    FigureCanvasAgg(fig)
    ax_r, ax_s, ax_m = fig.subplots(1, 3)

    ax_r.plot(its, [r["mean_return"] for r in h], "o-", label="mean of candidates")
    ax_r.plot(its, [r["elite_return"] for r in h], "s-", label=f"elite mean (k={result.config.k})")
    ax_r.plot(its, [r["best_return"] for r in h], "^-", label="best candidate")
    ax_r.set(xlabel="iteration", ylabel=f"return (mean of n={result.config.n} rollouts)", title="(a) return")
    ax_r.legend(fontsize=8)

    if h:
        prior = GaussianSpace(h[0]["mean"], h[0]["cov"])
        means = torch.tensor([h[0]["mean"]] + [r["new_mean"] for r in h], dtype=torch.float64)
        stds = torch.stack([prior.std] + [torch.tensor(r["new_cov"], dtype=torch.float64).diagonal().sqrt() for r in h])
        norms = [prior.cov_norm()] + [r["cov_norm"] for r in h]
    else:
        means = result.space.mean[None]
        stds = result.space.std[None]
        norms = [result.space.cov_norm()]
    x = list(range(len(norms)))
    ax_s.semilogy(x, norms, "o-", label=r"$\|\Sigma\|_F$")
    ax_s.axhline(result.config.eps, color="r", ls="--", label=f"eps = {result.config.eps:g}")
    ax_s.set(xlabel="iteration (0 = prior)", ylabel=r"$\|\Sigma\|_F$", title=r"(b) covariance norm")
    ax_s.legend(fontsize=8)

    off = means - means[0]
    for j, lab in enumerate(_dim_labels(off.shape[1])):
        (line,) = ax_m.plot(x, off[:, j].tolist(), "o-", label=lab)
        ax_m.fill_between(x, (off[:, j] - stds[:, j]).tolist(), (off[:, j] + stds[:, j]).tolist(),
                          color=line.get_color(), alpha=0.15)
    ax_m.set(xlabel="iteration (0 = prior)", ylabel="mean - prior mean (+-1 std)", title="(c) mean trajectory")
    ax_m.legend(fontsize=8)
    for ax in (ax_r, ax_s, ax_m):
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    fig.suptitle(f"CEM: {result.iterations} iterations, {result.rollouts} rollouts, stopped by {result.stopped_by}; "
                 f"best return {result.best_return:.4g}", fontsize=10)
    fig.tight_layout()
    save_atomic(lambda tmp: fig.savefig(tmp, format="png"), path_png)
    return Path(path_png)


__all__ = ["load_history", "plot_history", "save_history"]

"""How many rollouts CEM needs to bring a 3 cm prior within 1 cm: a model of a grasp step.

A grasp step's reward (``-|TCP - keypoint| + 0.5`` once the grasp holds) is modelled without
physics: ``-|x - x*| + 0.5 [|x - x*| < 2.5 cm]`` plus 2 mm of rollout noise. The prior's mean is
``x*`` plus 3 cm per axis, ``Sigma0 = (3 cm)^2 I``, as ``roboseek cem --prior-noise 0.03`` makes
it. For each budget (m candidates, k elites, T iterations, extra noise, kept elites) it runs Algorithm 1 on
``--trials`` priors and prints the median final error, the share within 1 cm, and the ratio of
the median to the prior's median (the reference, same run). Seconds, no simulator.

    python bench/cem_budget.py [--trials 150]

Writes ``bench_out/cem_budget.json``.
"""

from __future__ import annotations

import argparse
import json
import warnings
from pathlib import Path

import numpy as np
import torch

from roboseek_ms.cem.optimizer import CEMConfig, cross_entropy_method
from roboseek_ms.keypoints.attention import GaussianSpace

BUDGETS = [  # (m, k, T, noise_std, noise_decay, keep_elites)
    (8, 3, 4, 0.0, 0.8, 0), (8, 3, 4, 0.01, 0.8, 0), (8, 2, 4, 0.01, 0.8, 0), (16, 4, 2, 0.01, 0.8, 0),
    (8, 2, 6, 0.01, 0.8, 0), (8, 2, 8, 0.01, 0.8, 0), (8, 2, 8, 0.02, 0.7, 0), (12, 3, 6, 0.0, 0.8, 0),
    (12, 3, 6, 0.01, 0.8, 0), (12, 3, 6, 0.01, 0.8, 1), (12, 3, 6, 0.02, 0.7, 0),
    (12, 3, 6, 0.02, 0.7, 1),  # roboseek cem's and the pipeline's default
    (16, 4, 4, 0.01, 0.8, 0),
]


def run(m: int, k: int, t: int, noise: float, decay: float, trials: int, prior: float = 0.03,
        keep: int = 0) -> np.ndarray:
    errs = []
    for s in range(trials):
        g = torch.Generator().manual_seed(s)
        truth = torch.zeros(3, dtype=torch.float64)
        mu0 = truth + torch.randn(3, generator=g, dtype=torch.float64) * prior

        def reward(batch, g=g, truth=truth):
            d = torch.linalg.norm(batch.double() - truth, dim=-1)
            return -d + 0.5 * (d < 0.025) + torch.randn(len(batch), generator=g, dtype=torch.float64) * 0.002

        cfg = CEMConfig(m=m, n=1, k=k, max_iters=t, eps=1e-9, noise_std=noise, noise_decay=decay, keep_elites=keep,
                        seed=s)
        res = cross_entropy_method(reward, GaussianSpace.diagonal(mu0, torch.full((3,), prior, dtype=torch.float64)),
                                   cfg, progress=False)
        errs.append(float(torch.linalg.norm(res.space.mean - truth)))
    return np.asarray(errs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=150)
    ap.add_argument("--out", type=Path, default=Path("bench_out/cem_budget.json"))
    a = ap.parse_args()
    warnings.filterwarnings("ignore", message="CEM: min_std")
    g = torch.Generator().manual_seed(12345)
    prior_err = np.median(torch.linalg.norm(torch.randn(10_000, 3, generator=g) * 0.03, dim=-1).numpy())
    rows = []
    print(f"prior error median {1000 * prior_err:.1f} mm (reference)")
    for m, k, t, noise, decay, keep in BUDGETS:
        e = run(m, k, t, noise, decay, a.trials, keep=keep)
        rows.append({"m": m, "k": k, "iters": t, "noise_std": noise, "noise_decay": decay, "keep_elites": keep,
                     "rollouts": m * t,
                     "error_median_m": float(np.median(e)), "within_1cm": float((e < 0.01).mean()),
                     "ratio_vs_prior": float(np.median(e) / prior_err)})
        r = rows[-1]
        print(f"m={m:2d} k={k} T={t} noise {noise:.2f}x{decay} keep {keep}: {m * t:3d} rollouts, median {1000 * r['error_median_m']:5.1f} mm "
              f"(x{r['ratio_vs_prior']:.2f} the prior), within 1 cm {100 * r['within_1cm']:.0f}%", flush=True)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = a.out.with_suffix(".tmp")
    tmp.write_text(json.dumps({"trials": a.trials, "prior_error_median_m": float(prior_err), "rows": rows}, indent=1))
    tmp.replace(a.out)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()

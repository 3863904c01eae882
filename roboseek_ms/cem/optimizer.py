"""The cross-entropy method over a Gaussian attention space (RoboSeek, Algorithm 1).

Each iteration draws ``m`` keypoint candidates from N(mu, Sigma), runs ``n`` rollouts of each (all
``m*n`` of them in ONE batched ``evaluate`` call), averages the ``n`` returns per candidate, keeps the
top ``k`` candidates (the elites), refits mu and Sigma to the elites, and stops when ||Sigma|| < eps
or after T iterations.

Conventions
-----------
* A keypoint pose is a D-vector. The default is positions only, ``[x, y, z]`` (D=3, metres, robot
  base frame); the orientation then stays at a reference quaternion. Optionally
  ``[x, y, z, rx, ry, rz]`` (D=6): ``r`` is a rotation vector (axis * angle, radians) *relative to a
  reference quaternion, in the reference's own frame*: ``q = q_ref * exp(r)``, the same convention as
  :class:`~roboseek_ms.keypoints.attention.AttentionSpace`'s tilt and twist. Quaternions are wxyz.
  :func:`~roboseek_ms.keypoints.pose.pose_vector_to_pose` and
  :func:`~roboseek_ms.keypoints.pose.pose_to_pose_vector` convert, batched, in torch.
* ||Sigma|| is the **Frobenius** norm. It bounds the spectral norm from above
  (||S||_2 <= ||S||_F <= sqrt(D) ||S||_2), so ``eps`` in Frobenius is the stricter stop. Sigma is in
  squared units (m^2 for positions; rad^2 for rotation-vector entries, which then dominate a 6-D norm).
* The elites' covariance is the **maximum-likelihood** estimate (divide by ``k``, about the elites'
  own mean), then ``min_std**2 * I`` is added so Sigma stays positive-definite and never collapses.
* Candidate ``i``'s rollouts are rows ``i*n .. i*n+n-1`` of the batch (``repeat_interleave``).
* Every iteration evaluates before it tests the stop rule, so a run has at least one iteration; the
  rule is tested on the refitted Sigma.

A known limit of the method (not of this code): with the paper's update the mean travels only about
2-3 prior standard deviations in total before Sigma collapses, so the prior's Sigma must cover the
prior's error. ``noise_std``/``noise_decay`` (off by default) add the decaying extra noise of "noisy
CEM" (Szita and Lorincz, 2006) for priors that are far off, and ``keep_elites`` (off by default)
carries the best candidates of an iteration, with their returns, into the next one's elite
selection (elitism, as in iCEM: Pinneri et al., 2020), so that a good candidate is not lost to an
unlucky draw.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field

import torch

from roboseek_ms.keypoints.attention import GaussianSpace

# ----------------------------------------------------------------------------------------- config
@dataclass(frozen=True)
class CEMConfig:
    """Parameters of Algorithm 1. Defaults: m=16 candidates x n=4 rollouts, k=4 elites, T=8."""

    m: int = 16
    """Candidates sampled from N(mu, Sigma) per iteration."""
    n: int = 4
    """Rollouts per candidate; the candidate's return is their mean."""
    k: int = 4
    """Elites (top-k candidates by mean return) that mu and Sigma are refitted to. With k <= D the
    elites' covariance is rank-deficient (only min_std keeps it definite): prefer k > D."""
    max_iters: int = 8
    """T: the most iterations."""
    eps: float = 1e-5
    """Stop when the refitted covariance's Frobenius norm ||Sigma||_F < eps (squared units)."""
    min_std: float = 1e-4
    """``min_std**2 * I`` is added to every refitted Sigma so that it never collapses."""
    seed: int = 0
    """Seed of the sampling generator (rollout noise is the evaluator's business)."""
    noise_std: float = 0.0
    """Extension, off by default (the paper's algorithm): extra std added to every refitted Sigma's
    diagonal, ``(noise_std * noise_decay**t)**2 * I`` after iteration t (0-based)."""
    noise_decay: float = 0.8
    """Per-iteration factor of ``noise_std``; in (0, 1]."""
    keep_elites: int = 0
    """Extension, off by default: the best ``keep_elites`` elites of an iteration (with their
    returns, not rolled out again) compete with the next iteration's ``m`` candidates for its
    ``k`` elites; at most ``k``."""

    def __post_init__(self):
        for name in ("m", "n", "k", "max_iters", "seed", "keep_elites"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int):
                raise TypeError(f"CEM config: {name}={v!r} must be an integer")
        for name in ("m", "n", "k", "max_iters"):
            v = getattr(self, name)
            if v <= 0:
                raise ValueError(f"CEM config: {name}={v} must be a positive integer")
        for name in ("eps", "min_std", "noise_decay"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"CEM config: {name}={v!r} must be a positive finite number")
        if not (isinstance(self.noise_std, (int, float)) and math.isfinite(self.noise_std) and self.noise_std >= 0):
            raise ValueError(f"CEM config: noise_std={self.noise_std!r} must be a finite number >= 0")
        if self.noise_decay > 1:
            raise ValueError(f"CEM config: noise_decay={self.noise_decay} must be in (0, 1]")
        if self.k > self.m:
            raise ValueError(f"CEM config: k={self.k} elites > m={self.m} candidates")
        if not 0 <= self.keep_elites <= self.k:
            raise ValueError(f"CEM config: keep_elites={self.keep_elites} must be in [0, k={self.k}]")

    def as_dict(self) -> dict:
        return asdict(self)


# ------------------------------------------------------------------------------------ the loop
@dataclass
class CEMResult:
    """What :func:`cross_entropy_method` found."""

    space: GaussianSpace
    """The final (refitted) attention space; its mean is the keypoint the executor uses."""
    best: torch.Tensor
    """The candidate with the highest mean return over all iterations, [D] float64 (optimistic
    under rollout noise: it won a maximum)."""
    best_return: float
    iterations: int
    rollouts: int
    """Env rollouts run in all: iterations * m * n."""
    stopped_by: str
    """"eps" (||Sigma||_F < eps), "max_iters" (T reached) or "callback" (the callback asked)."""
    history: list[dict] = field(default_factory=list)
    """One record per iteration; see :func:`cross_entropy_method`."""
    config: CEMConfig = field(default_factory=CEMConfig)
    initial: GaussianSpace | None = None

    def to_dict(self) -> dict:
        return {
            "space": self.space.to_dict(),
            "initial": self.initial.to_dict() if self.initial is not None else None,
            "best": self.best.tolist(),
            "best_return": self.best_return,
            "iterations": self.iterations,
            "rollouts": self.rollouts,
            "stopped_by": self.stopped_by,
            "cov_norm": "frobenius",
            "config": self.config.as_dict(),
            "history": self.history,
        }

    @classmethod
    def from_dict(cls, d: Mapping) -> CEMResult:
        return cls(
            space=GaussianSpace.from_dict(d["space"]),
            best=torch.tensor(d["best"], dtype=torch.float64),
            best_return=float(d["best_return"]),
            iterations=int(d["iterations"]),
            rollouts=int(d["rollouts"]),
            stopped_by=str(d["stopped_by"]),
            history=list(d.get("history", [])),
            config=CEMConfig(**d.get("config", {})),
            initial=GaussianSpace.from_dict(d["initial"]) if d.get("initial") else None,
        )


Evaluate = Callable[[torch.Tensor], torch.Tensor]


def cross_entropy_method(evaluate: Evaluate, space0: GaussianSpace, cfg: CEMConfig = CEMConfig(),
                         progress: bool = True,
                         callback: Callable[[dict, GaussianSpace], bool | None] | None = None) -> CEMResult:
    """Refine ``space0`` with Algorithm 1.

    ``evaluate(batch)`` gets the whole iteration at once: ``batch`` is a float32 CPU tensor
    ``[m*n, D]``, each candidate repeated n times (candidate i in rows i*n .. i*n+n-1); it runs all
    ``m*n`` rollouts together (one batched env of ``num_envs = m*n``; move the tensor to the env's
    device) and returns their returns, ``[m*n]`` (any device). It is called exactly once per
    iteration.

    ``callback(record, space)`` runs after each iteration with that iteration's history record and the
    refitted space; a truthy return stops the run (``stopped_by="callback"``).

    History records (plain JSON types): ``iteration`` (1-based), ``mean``/``cov`` (the distribution
    the candidates were drawn from), ``candidates`` [m][D], ``returns`` [m] (mean per candidate),
    ``returns_std`` [m] (over its n rollouts), ``elite_indices`` [k] (best first), ``mean_return``
    (over candidates), ``elite_return`` (mean over elites), ``best_return`` (this iteration's best
    candidate), ``new_mean``/``new_cov`` (the refit), ``cov_norm`` (||new_cov||_F), ``noise_std``,
    and ``carried``/``carried_returns``: the elites kept from the previous iteration
    (``keep_elites``); ``elite_indices`` count the ``m`` candidates first, then the carried ones.
    """
    from tqdm.auto import tqdm

    if not isinstance(space0, GaussianSpace):
        raise TypeError(f"space0 must be a GaussianSpace, got {type(space0).__name__}")
    m, n, k, d = cfg.m, cfg.n, cfg.k, space0.dim
    floor_norm = cfg.min_std**2 * math.sqrt(d)
    if floor_norm >= cfg.eps:
        warnings.warn(f"CEM: min_std={cfg.min_std} alone gives ||Sigma||_F >= {floor_norm:.3g} >= eps={cfg.eps}; "
                      "the eps stop can never fire", stacklevel=2)
    gen = torch.Generator().manual_seed(cfg.seed)
    eye = torch.eye(d, dtype=torch.float64)
    space = space0
    history: list[dict] = []
    best, best_return = space0.mean.clone(), -math.inf
    carried = torch.zeros(0, d, dtype=torch.float64)
    carried_ret = torch.zeros(0, dtype=torch.float64)
    stopped_by = "max_iters"

    bar = tqdm(total=cfg.max_iters, disable=not progress, desc="CEM", unit="it")
    try:
        for t in range(cfg.max_iters):
            cands = space.sample(m, gen)  # [m, D]
            batch = cands.repeat_interleave(n, dim=0).to(torch.float32)  # [m*n, D]
            out = evaluate(batch)
            ret = torch.as_tensor(out).detach().to("cpu", torch.float64)
            if ret.numel() != m * n or ret.ndim not in (1, 2) or (ret.ndim == 2 and ret.shape[1] != 1):
                raise ValueError(f"CEM: evaluate must return [m*n] = [{m * n}] returns for a batch of "
                                 f"[{m * n}, {d}], got shape {list(ret.shape)}")
            ret = ret.reshape(m, n)
            if not torch.isfinite(ret).all():
                bad = (~torch.isfinite(ret)).reshape(-1).nonzero().flatten().tolist()
                raise ValueError(f"CEM: evaluate returned non-finite returns in rows {bad[:10]}"
                                 f"{' ...' if len(bad) > 10 else ''} (iteration {t + 1})")
            returns = ret.mean(1)  # [m]
            pool, pool_ret = torch.cat([cands, carried]), torch.cat([returns, carried_ret])
            elite_idx = pool_ret.topk(k).indices  # best first; >= m: carried from the last iteration
            elites = pool[elite_idx]
            new_mean = elites.mean(0)
            dev = elites - new_mean
            new_cov = dev.T @ dev / k  # maximum likelihood
            noise = cfg.noise_std * cfg.noise_decay**t
            new_cov = (new_cov + new_cov.T) / 2 + (cfg.min_std**2 + noise**2) * eye
            new_space = GaussianSpace(new_mean, new_cov)
            norm = new_space.cov_norm()

            i_best = int(returns.argmax())
            if returns[i_best].item() > best_return:
                best, best_return = cands[i_best].clone(), returns[i_best].item()
            record = {
                "iteration": t + 1,
                "mean": space.mean.tolist(),
                "cov": space.cov.tolist(),
                "candidates": cands.tolist(),
                "returns": returns.tolist(),
                "returns_std": (ret.std(1, unbiased=False)).tolist(),
                "elite_indices": elite_idx.tolist(),
                "mean_return": returns.mean().item(),
                "elite_return": pool_ret[elite_idx].mean().item(),
                "best_return": returns[i_best].item(),
                "new_mean": new_mean.tolist(),
                "new_cov": new_space.cov.tolist(),
                "cov_norm": norm,
                "noise_std": noise,
                "carried": carried.tolist(),
                "carried_returns": carried_ret.tolist(),
            }
            carried = elites[: cfg.keep_elites].clone()
            carried_ret = pool_ret[elite_idx][: cfg.keep_elites].clone()
            history.append(record)
            space = new_space
            bar.update(1)
            bar.set_postfix(best=f"{best_return:.4g}", cov=f"{norm:.2e}")
            if callback is not None and callback(record, space):
                stopped_by = "callback"
                break
            if norm < cfg.eps:
                stopped_by = "eps"
                break
    finally:
        bar.close()

    it = len(history)
    return CEMResult(space=space, best=best, best_return=best_return, iterations=it, rollouts=it * m * n,
                     stopped_by=stopped_by, history=history, config=cfg, initial=space0)


# --------------------------------------------------------------------------------- outputs


__all__ = ["CEMConfig", "CEMResult", "GaussianSpace", "cross_entropy_method"]

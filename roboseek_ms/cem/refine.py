"""Refining one step's attention space with CEM (Algorithm 1) in the sim world.

``refine_step`` takes the step's start state (:mod:`roboseek_ms.cem.objective`), the prior's
attention space N(mu0, Sigma0) over the keypoint's position and the *basis* the refinement is
kept relative to (the step's keypoint as the method would have it without refinement: the
noise-free perception of a perceived keypoint, or the derived keypoint's frame), and returns the
refined space, the returns of the prior, the final mean and the basis (judged the same way), and
the refined mean in the basis's frame (the residual, or the derived step's offset).

The CPU simulator holds one env per process, so the m*n rollouts of an iteration are shared
between this process and a :class:`~roboseek_ms.cem.pool.RolloutPool`'s workers, each with its
own env at the same start state.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch

from roboseek_ms.cem.objective import StepStart, rollout_candidates
from roboseek_ms.cem.optimizer import CEMConfig, CEMResult, cross_entropy_method
from roboseek_ms.cem.pool import state_fingerprint
from roboseek_ms.keypoints.attention import GaussianSpace
from roboseek_ms.utils.geometry import quat_to_matrix


@dataclass
class StepRefinement:
    report: dict
    result: CEMResult
    in_basis: list[float]
    """The refined mean in the basis's frame, [3] metres."""


def refine_step(env, start: StepStart, space0: GaussianSpace, basis_pos: torch.Tensor, basis_quat: torch.Tensor,
                cfg: CEMConfig, reacher, pool=None, reach_gap_weight: float = 1.0, rollout_qpos_noise: float = 0.005,
                progress: bool = True, judge_rollouts: int = 3) -> StepRefinement:
    """CEM on the step from ``start`` (module docstring). The prior's mean, the final mean and the
    basis are then judged with ``judge_rollouts`` rollouts each, the arm's start perturbed by
    ``rollout_qpos_noise`` rad: one rollout each left a flat landscape's noise in the decision to
    keep a refinement (a 3.7 cm residual along the banana that grasped it near its tip)."""
    u = env.unwrapped
    step = u.step_by_name(start.step_name)
    if step.gripper != "open_then_close":
        reach_gap_weight = 0.0  # the other steps' rewards measure their outcome (objective docstring)
    t0 = time.time()
    parallel = pool is not None and pool.workers > 0
    if parallel:
        start.restore(env)
        pool.prepare(start, state_fingerprint(env))
    noise = rollout_qpos_noise if cfg.n > 1 else 0.0
    count = {"n": 0}

    def rollout(batch: torch.Tensor, qpos_noise: float = noise):
        ids = list(range(count["n"], count["n"] + len(batch)))
        count["n"] += len(batch)

        def local(rows, ids_):
            return rollout_candidates(env, start, reacher, rows, ids_, qpos_noise, start.seed)

        res = pool.map(local, batch, ids, qpos_noise, start.seed) if parallel else local(batch, ids)
        r, s, gap = zip(*res)
        return torch.tensor(r), torch.tensor(s), torch.tensor(gap)

    def evaluate(batch):
        r, _, gap = rollout(batch)
        return r - reach_gap_weight * gap

    res = cross_entropy_method(evaluate, space0, cfg, progress=progress)
    mu0, final = space0.mean.float(), res.space.mean.float()
    basis_pos = basis_pos.reshape(3).float()
    n = max(1, judge_rollouts)
    r, s, gap = rollout(torch.stack([mu0] * n + [final] * n + [basis_pos] * n), rollout_qpos_noise if n > 1 else 0.0)
    parts = {k: (r[i * n:(i + 1) * n], s[i * n:(i + 1) * n], gap[i * n:(i + 1) * n])
             for i, k in enumerate(("prior", "final", "basis"))}
    R = quat_to_matrix(basis_quat.reshape(4).double())
    in_basis = (R.T @ (final.double() - basis_pos.double())).tolist()
    rep = {"step": step.name, "keypoint": f"{step.object}/{step.keypoint}", "seed": start.seed,
           "source": "perceived" if step.perceived else f"derived in {step.frame}",
           "previous_steps_succeeded": all(b["success"] for b in start.before), "reach_gap_weight": reach_gap_weight,
           "mean_prior": mu0.tolist(), "mean_final": final.tolist(), "basis": basis_pos.tolist(),
           "refined_in_basis_frame": in_basis, "iterations": res.iterations, "rollouts": count["n"],
           "stopped_by": res.stopped_by, "wall_time_s": time.time() - t0}
    for k, (rr, ss, gg) in parts.items():
        rep[f"reward_{k}"] = float(rr.mean())
        rep[f"reach_gap_{k}_m"] = float(gg.mean())
        rep[f"return_{k}"] = float((rr - reach_gap_weight * gg).mean())
        rep[f"success_{k}"] = float(ss.float().mean())
    return StepRefinement(rep, res, in_basis)

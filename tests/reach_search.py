"""The IK search the task layouts were found by (kept as tests by the tasks' layout tests)."""

from __future__ import annotations

import math

import torch

from roboseek_ms.utils.geometry import quat_to_matrix


def best_ik(uid: str, poses, starts: int = 6, iters: int = 150):
    """Best of ``starts`` IK starts (the rest pose and perturbed ones) per pose [(pos [3], quat
    [4]), ...] -> (model, q [n, dof], position error [n] m, rotation error [n] rad)."""
    from roboseek_ms.agents import agent_class
    from roboseek_ms.agents.kinematics import homogeneous, solve_ik
    from roboseek_ms.agents.model import robot_model

    model = robot_model(uid)
    p = torch.stack([x[0] for x in poses]).double()
    R = quat_to_matrix(torch.stack([x[1] for x in poses]).double())
    goal = homogeneous(R, p)
    rest = torch.tensor(agent_class(uid).keyframes["rest"].qpos[: model.chain.dof]).double()
    g = torch.Generator().manual_seed(0)
    n = len(poses)
    best, bq = torch.full((n,), math.inf, dtype=torch.float64), torch.zeros(n, model.chain.dof, dtype=torch.float64)
    bpe, bre = best.clone(), best.clone()
    for k in range(starts):
        q0 = rest + (0.5 if k else 0.0) * torch.randn(model.chain.dof, generator=g, dtype=torch.float64)
        q0 = torch.minimum(torch.maximum(q0, model.lower), model.upper).expand(n, -1)
        q, pe, re = solve_ik(model.chain, goal, q0, model.lower, model.upper, iters=iters)
        better = pe + 0.1 * re < best
        best = torch.where(better, pe + 0.1 * re, best)
        bq[better], bpe[better], bre[better] = q[better], pe[better], re[better]
    return model, bq, bpe, bre


def in_fresh_env(make, run, seed: int):
    """``run(env, seed)`` in an env of its own (``make()``), closed after: an episode's outcome
    then depends on its seed alone. PhysX's solver caches lie outside the state, so an env that
    ran other episodes first can end one otherwise: in the full suite's shared env, Drawer
    Pick-Out's seeds 1, 19 and one more failed, and seed 1 succeeds alone."""
    e = make()
    try:
        return run(e, seed)
    finally:
        e.close()

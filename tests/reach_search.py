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


class TrueKeypoints:
    """PRIVILEGED (tests only): the env's ground-truth keypoints (and tool points, for a step with
    a ``tool``); ``derived="nominal"``: derived steps from the task's nominal offsets instead."""

    def __init__(self, u, derived: str = "true"):
        from roboseek_ms.eval.methods import nominal_offsets
        from roboseek_ms.execute.episode import KeypointSource

        self.u = u
        self.derived = KeypointSource(offsets=nominal_offsets(u.task_steps)) if derived == "nominal" else None

    def __call__(self, robot, step, memory):
        from roboseek_ms.tasks.steps import step_keypoint_pose

        if self.derived is not None and not step.perceived:
            return self.derived(robot, step, memory)
        return step_keypoint_pose(self.u, step)

    def tool_point(self, robot, step, memory):
        return self.u.keypoint_pose(*step.tool)[0]


def run_scripted(env, seed: int, derived: str = "true", after=None):
    """PRIVILEGED (tests only, never a method): the executor under the boundary with
    :class:`TrueKeypoints`, the IK reacher, from ``env.reset(seed)``. Returns (the unwrapped env,
    the judge's verdict per step, ``execute_task``'s result, ``evaluate()``). ``after(step)``: called
    after each step is judged."""
    from roboseek_ms.execute.episode import execute_task
    from roboseek_ms.execute.reachers import load_reacher
    from roboseek_ms.execute.robot import robot_view

    u = env.unwrapped
    env.reset(seed=seed)
    robot = robot_view(env, seed)
    judged = {}

    def judge(st, o):
        judged[st.name] = bool(st.success(u)[0])
        if after is not None:
            after(st)

    out = execute_task(robot, u.task_steps, TrueKeypoints(u, derived), load_reacher(robot.facts, "ik"), after_step=judge)
    return u, judged, out, u.evaluate()

"""ReKep's two solvers over end-effector poses, ported from its sources (huangwl18/ReKep @ 7ec6480,
``subgoal_solver.py``, ``path_solver.py``, ``utils.py``; weights and thresholds as the project's
notes record them, ``notes/baselines.md`` sections 1.4 and 5.2).

Both optimise TCP poses in task space: a pose is 6 numbers normalised to [-1, 1], its position
within the workspace ``bounds`` and a rotation vector (|.| <= pi) *relative to the current TCP
orientation* (ReKep uses Euler angles; a rotation vector about the current pose has no gimbal
seam near the start). Keypoints on what the hand holds are assumed rigidly attached to it
(``transform_keypoints``): they move with a candidate pose.

- :class:`SubgoalSolver`: collision ``0.8 sum max(0, 0.10 - d)`` over the hand's collision points,
  pose regularisation ``1.0 (|dpos| + 1.5 angle)`` to the current pose, reachability ``20 descents
  / 20`` plus ``0.2 clip(|q_ik - q_reset|, 0, 3)`` (3 where IK fails), for grasp stages
  ``10 (1 - approach . [0, 0, -1])`` (ReKep's hard-coded top-down preference; our TCP's approach
  axis is z), constraints ``200 sum max(0, f)`` over the stage's sub-goal and path constraints.
  First solve of a stage: ``dual_annealing`` with an SLSQP local search, then SLSQP from its best
  point; later: SLSQP warm-started from the last successful solution. Success: every violation <= ``CONSTRAINT_TOLERANCE`` and IK
  feasible.
- :class:`PathSolver`: ``clip(ceil(max(dpos / 0.20, drot / 0.78)), 3, 6)`` control poses from the
  current to the sub-goal pose (the interior ones are the variables), densely interpolated at
  2 cm / 0.10 rad; collision ``0.5 sum max(0, 0.20 - d)`` over the interior dense poses, path
  length ``4 (pos + rot)``, IK ``20 descents / 20`` per control pose, path constraints ``200 sum
  max(0, f)`` over every dense pose. First solve: ``dual_annealing`` without local search, then
  SLSQP from its best point; later: SLSQP warm-started. The result is spline-interpolated at 5 cm / 0.34 rad.

What differs from ReKep (``docs/baselines.md``): the IK is the project's damped least squares
(:mod:`roboseek_ms.agents.kinematics`) counted in iterations to converge, not Lula's CCD; the
distance field is an unsigned distance to the trial's depth point cloud (a KD-tree), not a mesh
SDF; and ``dual_annealing``'s ``maxfun`` is far below ReKep's 5000 (``SolverBudget``), since one
IK costs milliseconds on these 2-core CPUs.

Pure numpy, scipy and torch: no simulator; ``tests/test_rekep.py`` drives it with hand-made
constraints and a fake reachability.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
from scipy.interpolate import make_interp_spline
from scipy.optimize import dual_annealing, minimize
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation, RotationSpline, Slerp

# ---------------------------------------------------------------- ReKep's weights and thresholds
CONSTRAINT_TOLERANCE = 1e-4
"""A solution succeeds only where every constraint violation is at most this."""
BACKTRACK_TOLERANCE = 0.10
"""A path constraint violated by more than this sends the executor back (``main.py``)."""
SUBGOAL_WEIGHTS = {"collision": 0.8, "collision_threshold": 0.10, "reg_pos": 1.0, "reg_rot": 1.5, "ik": 20.0,
                   "reset": 0.2, "grasp": 10.0, "constraint": 200.0}
PATH_WEIGHTS = {"collision": 0.5, "collision_threshold": 0.20, "length": 4.0, "ik": 20.0, "constraint": 200.0}
PATH_STEP = (0.20, 0.78)
"""m, rad per control pose of the path solver (3 to 6 control poses, start and goal included)."""
DENSE_STEP = (0.02, 0.10)
"""m, rad: the dense interpolation the path cost is evaluated on."""
OUTPUT_STEP = (0.05, 0.34)
"""m, rad: the spacing of the executed waypoints."""
DOWN = np.array([0.0, 0.0, -1.0])


@dataclass(frozen=True)
class SolverBudget:
    """Function evaluations: ReKep's ``sampling_maxfun`` is 5000 and SLSQP's ``maxiter`` 200; a
    reachability cost here is a few milliseconds of IK, so the global stage gets fewer (stated
    beside every figure)."""

    subgoal_maxfun: int = 400
    path_maxfun: int = 300
    local_maxiter: int = 60


# ---------------------------------------------------------------- poses
@dataclass
class PoseSpace:
    """The normalisation of a pose to 6 numbers in [-1, 1] (module docstring)."""

    bounds_min: np.ndarray
    bounds_max: np.ndarray
    ref_rot: Rotation
    """The orientation rotation vectors are relative to (the current TCP's)."""

    def __post_init__(self):
        self.bounds_min = np.asarray(self.bounds_min, float)
        self.bounds_max = np.asarray(self.bounds_max, float)
        if self.bounds_min.shape != (3,) or self.bounds_max.shape != (3,) or np.any(self.bounds_max <= self.bounds_min):
            raise ValueError(f"PoseSpace: bounds must be two 3-vectors with max > min, got {self.bounds_min.tolist()}, "
                             f"{self.bounds_max.tolist()}")

    def to_x(self, pos: np.ndarray, rot: Rotation) -> np.ndarray:
        p = (np.asarray(pos, float) - self.bounds_min) / (self.bounds_max - self.bounds_min) * 2 - 1
        r = (rot * self.ref_rot.inv()).as_rotvec() / math.pi
        return np.clip(np.concatenate([p, r]), -1, 1)

    def from_x(self, x: np.ndarray) -> tuple[np.ndarray, Rotation]:
        x = np.asarray(x, float)
        pos = (x[:3] + 1) / 2 * (self.bounds_max - self.bounds_min) + self.bounds_min
        return pos, Rotation.from_rotvec(x[3:6] * math.pi) * self.ref_rot


def pose_matrix(pos: np.ndarray, rot: Rotation) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rot.as_matrix()
    T[:3, 3] = pos
    return T


def transform_keypoints(T_new: np.ndarray, keypoints: np.ndarray, movable: np.ndarray, T_now: np.ndarray) -> np.ndarray:
    """Keypoints [K, 3] with the ``movable`` ones (held by the hand) carried from the hand's pose
    ``T_now`` to ``T_new`` (ReKep's rigid-attachment assumption)."""
    out = np.array(keypoints, float, copy=True)
    if np.any(movable):
        rel = T_new @ np.linalg.inv(T_now)
        out[movable] = out[movable] @ rel[:3, :3].T + rel[:3, 3]
    return out


def angle_between(a: Rotation, b: Rotation) -> float:
    return float((a.inv() * b).magnitude())


# ---------------------------------------------------------------- scene
@dataclass
class Scene:
    """What the solvers know of the world at this re-plan: the collision cloud (world points
    [M, 3], from the trial's depth, the robot and what it holds taken out) and the hand's
    collision points in the TCP frame [P, 3]."""

    cloud: np.ndarray | None = None
    hand_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    def __post_init__(self):
        self._tree = cKDTree(self.cloud) if self.cloud is not None and len(self.cloud) else None

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance (m) of world points [P, 3] to the cloud (inf where there is none)."""
        if self._tree is None:
            return np.full(len(points), np.inf)
        return self._tree.query(points, k=1)[0]

    def collision(self, T: np.ndarray, threshold: float) -> float:
        """``sum max(0, threshold - d)`` over the hand's points at pose ``T``."""
        if self._tree is None or not len(self.hand_points):
            return 0.0
        pts = self.hand_points @ T[:3, :3].T + T[:3, 3]
        return float(np.clip(threshold - self.distance(pts), 0.0, None).sum())


# ---------------------------------------------------------------- reachability
@dataclass
class IKResult:
    success: bool
    descents: int
    q: np.ndarray


class Reachability:
    """Reachability by the project's IK (damped least squares on :mod:`roboseek_ms.agents.kinematics`),
    seeded at the current joints, counted in iterations until it converges (ReKep: Lula's
    ``num_descents``, at most 20). ``base_pos``/``base_quat``: where the robot stands (wxyz)."""

    def __init__(self, uid: str, base_pos, base_quat, rest_qpos, max_iters: int = 20, pos_tol: float = 0.005,
                 rot_tol: float = 0.05):
        import torch

        from roboseek_ms.agents.model import robot_model

        self._torch = torch
        self.model = robot_model(uid)
        self.max_iters, self.pos_tol, self.rot_tol = int(max_iters), float(pos_tol), float(rot_tol)
        w, x, y, z = (float(v) for v in base_quat)
        self.base_R = Rotation.from_quat([x, y, z, w]).as_matrix()
        self.base_p = np.asarray(base_pos, float)
        self.rest = np.asarray(rest_qpos, float)[: self.model.chain.dof]
        self.seed = self.rest.copy()

    def __call__(self, T_world: np.ndarray | Sequence[np.ndarray]) -> list[IKResult]:
        """IK for world poses [B, 4, 4] from ``self.seed`` (the current joints)."""
        torch = self._torch
        from roboseek_ms.agents.kinematics import rotation_error

        T = np.asarray(T_world, float).reshape(-1, 4, 4)
        b = len(T)
        goal_R = np.einsum("ji,bjk->bik", self.base_R, T[:, :3, :3])
        goal_p = (T[:, :3, 3] - self.base_p) @ self.base_R
        gR, gp = torch.as_tensor(goal_R), torch.as_tensor(goal_p)
        chain, lower, upper = self.model.chain, self.model.lower, self.model.upper
        q = torch.as_tensor(np.tile(self.seed, (b, 1)))
        w = torch.tensor([1, 1, 1, 0.3, 0.3, 0.3], dtype=q.dtype)
        eye = torch.eye(6, dtype=q.dtype)
        done = torch.zeros(b, dtype=torch.bool)
        descents = torch.full((b,), self.max_iters)
        for i in range(self.max_iters + 1):
            t, j = chain.forward_jacobian(q)
            ep = gp - t[:, :3, 3]
            er = rotation_error(t[:, :3, :3], gR)
            ok = (ep.norm(dim=-1) <= self.pos_tol) & (er.norm(dim=-1) <= self.rot_tol)
            newly = ok & ~done
            descents[newly] = i
            done |= ok
            if bool(done.all()) or i == self.max_iters:
                break
            e = torch.cat([ep, er], -1) * w
            jw = j * w[None, :, None]
            jt = jw.transpose(-1, -2)
            dq = (jt @ torch.linalg.solve(jw @ jt + 0.05**2 * eye, e[..., None]))[..., 0]
            dq = torch.where(done[:, None], torch.zeros_like(dq), dq.clamp(-0.3, 0.3))
            q = torch.minimum(torch.maximum(q + dq, lower), upper)
        qn = q.numpy()
        return [IKResult(bool(done[k]), int(descents[k]), qn[k]) for k in range(b)]


# ---------------------------------------------------------------- constraints
def violations(fns: Sequence[Callable], ee: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
    """``max(0, f(ee, keypoints))`` per constraint function."""
    return np.array([max(0.0, float(f(ee, keypoints))) for f in fns])


@dataclass
class Problem:
    """One stage's optimisation inputs, from the robot's own knowledge: the TCP pose now, the
    keypoints now [K, 3] (ReKep's numbering, without the end-effector), which of them the hand
    holds, the stage's constraint functions."""

    tcp_pos: np.ndarray
    tcp_rot: Rotation
    keypoints: np.ndarray
    movable: np.ndarray
    subgoal_constraints: Sequence[Callable] = ()
    path_constraints: Sequence[Callable] = ()
    is_grasp_stage: bool = False
    obstacles: Scene = field(default_factory=Scene)
    bounds_min: np.ndarray = field(default_factory=lambda: np.array([0.0, -0.7, 0.0]))
    bounds_max: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.7, 0.8]))

    @property
    def T_now(self) -> np.ndarray:
        return pose_matrix(self.tcp_pos, self.tcp_rot)

    def space(self) -> PoseSpace:
        return PoseSpace(self.bounds_min, self.bounds_max, self.tcp_rot)


@dataclass
class SubgoalResult:
    pos: np.ndarray
    rot: Rotation
    success: bool
    cost: float
    debug: dict


class SubgoalSolver:
    """ReKep's sub-goal solver (module docstring). ``reach(Ts) -> [IKResult]``: reachability."""

    def __init__(self, reach: Callable, budget: SolverBudget = SolverBudget(), seed: int = 0):
        self.reach, self.budget, self.seed = reach, budget, int(seed)
        self.last_x: np.ndarray | None = None

    def reset(self) -> None:
        """A new stage: the next solve is global again."""
        self.last_x = None

    def terms(self, x: np.ndarray, pr: Problem, space: PoseSpace) -> dict:
        w = SUBGOAL_WEIGHTS
        pos, rot = space.from_x(x)
        T = pose_matrix(pos, rot)
        kps = transform_keypoints(T, pr.keypoints, pr.movable, pr.T_now)
        out = {"collision": w["collision"] * pr.obstacles.collision(T, w["collision_threshold"]),
               "reg": w["reg_pos"] * float(np.linalg.norm(pos - pr.tcp_pos)) + w["reg_pos"] * w["reg_rot"] * angle_between(rot, pr.tcp_rot)}
        ik = self.reach([T])[0]
        reset = min(max(float(np.linalg.norm(ik.q - self.reach.rest)), 0.0), 3.0) if ik.success and hasattr(self.reach, "rest") else (
            0.0 if ik.success else 3.0)
        out["ik"] = w["ik"] * ik.descents / getattr(self.reach, "max_iters", 20) + w["reset"] * reset
        if pr.is_grasp_stage:
            out["grasp"] = w["grasp"] * (1.0 - float(rot.as_matrix()[:, 2] @ DOWN))
        sv = violations(pr.subgoal_constraints, pos, kps)
        pv = violations(pr.path_constraints, pos, kps)
        out["constraint"] = w["constraint"] * float(sv.sum() + pv.sum())
        out["_violation"] = float(max(sv.max(initial=0.0), pv.max(initial=0.0)))
        out["_ik_success"] = ik.success
        return out

    def solve(self, pr: Problem) -> SubgoalResult:
        space = pr.space()

        def cost(x):
            return float(sum(v for k, v in self.terms(x, pr, space).items() if not k.startswith("_")))

        warm = self.last_x is not None
        x0 = space.to_x(pr.tcp_pos, pr.tcp_rot) if not warm else space.to_x(*self.last_x)
        bounds = [(-1.0, 1.0)] * 6
        local = {"method": "SLSQP", "bounds": bounds, "options": {"maxiter": self.budget.local_maxiter}}
        nfev = 0
        if not warm:  # global, then (below) SLSQP from its best point: with a budget this far below
            # ReKep's 5000 evaluations the annealer's own local searches are cut short
            g = dual_annealing(cost, bounds, x0=x0, maxfun=self.budget.subgoal_maxfun, seed=self.seed,
                               minimizer_kwargs=local)
            x0, nfev = g.x, g.nfev
        r = minimize(cost, x0, **local)
        r.nfev += nfev
        x = np.clip(r.x, -1, 1)
        t = self.terms(x, pr, space)
        ok = t["_violation"] <= CONSTRAINT_TOLERANCE and t["_ik_success"]
        pos, rot = space.from_x(x)
        if ok:  # kept as a world pose: the next problem's normalisation is about its own TCP
            self.last_x = (pos, rot)
        return SubgoalResult(pos, rot, bool(ok), float(r.fun),
                             {k: (round(v, 5) if isinstance(v, float) else v) for k, v in t.items()} | {"nfev": int(r.nfev)})


# ---------------------------------------------------------------- paths
def dense_poses(ps: Sequence[np.ndarray], rs: Sequence[Rotation], step=DENSE_STEP) -> tuple[np.ndarray, Rotation]:
    """Linear positions and slerped rotations through control poses, at most ``step`` apart."""
    out_p, out_r = [ps[0]], [rs[0].as_quat()]
    for a in range(len(ps) - 1):
        d = float(np.linalg.norm(ps[a + 1] - ps[a]))
        ang = angle_between(rs[a], rs[a + 1])
        n = max(1, int(math.ceil(max(d / step[0], ang / step[1]))))
        slerp = Slerp([0.0, 1.0], Rotation.from_quat([rs[a].as_quat(), rs[a + 1].as_quat()]))
        for i in range(1, n + 1):
            s = i / n
            out_p.append(ps[a] + (ps[a + 1] - ps[a]) * s)
            out_r.append(slerp([s]).as_quat()[0])
    return np.array(out_p), Rotation.from_quat(np.array(out_r))


def control_count(p0, r0, p1, r1) -> int:
    d = float(np.linalg.norm(np.asarray(p1) - np.asarray(p0)))
    return int(np.clip(math.ceil(max(d / PATH_STEP[0], angle_between(r0, r1) / PATH_STEP[1])), 3, 6))


@dataclass
class PathResult:
    positions: np.ndarray
    """[W, 3] the waypoints to execute (the start excluded, the goal last)."""
    rotations: Rotation
    success: bool
    cost: float
    debug: dict


class PathSolver:
    """ReKep's path solver (module docstring)."""

    def __init__(self, reach: Callable, budget: SolverBudget = SolverBudget(), seed: int = 0):
        self.reach, self.budget, self.seed = reach, budget, int(seed)
        self.last_x: np.ndarray | None = None

    def reset(self) -> None:
        self.last_x = None

    def _controls(self, x, pr, space, goal_pos, goal_rot):
        n_int = len(x) // 6
        ps, rs = [pr.tcp_pos], [pr.tcp_rot]
        for i in range(n_int):
            p, r = space.from_x(x[6 * i: 6 * i + 6])
            ps.append(p)
            rs.append(r)
        return ps + [goal_pos], rs + [goal_rot]

    def terms(self, x, pr: Problem, space: PoseSpace, goal_pos, goal_rot) -> dict:
        w = PATH_WEIGHTS
        ps, rs = self._controls(x, pr, space, goal_pos, goal_rot)
        dp, dr = dense_poses(ps, rs)
        mats = dr.as_matrix()
        col = 0.0
        for k in range(1, len(dp) - 1):
            col += pr.obstacles.collision(_T(dp[k], mats[k]), w["collision_threshold"])
        length = float(np.linalg.norm(np.diff(dp, axis=0), axis=-1).sum()
                       + sum(angle_between(dr[k], dr[k + 1]) for k in range(len(dp) - 1)))
        iks = self.reach([pose_matrix(p, r) for p, r in zip(ps[1:-1], rs[1:-1])]) if len(ps) > 2 else []
        ik = sum(res.descents for res in iks) / getattr(self.reach, "max_iters", 20)
        viol, worst = 0.0, 0.0
        if pr.path_constraints:
            for k in range(len(dp)):
                T = _T(dp[k], mats[k])
                v = violations(pr.path_constraints, dp[k], transform_keypoints(T, pr.keypoints, pr.movable, pr.T_now))
                viol += float(v.sum())
                worst = max(worst, float(v.max(initial=0.0)))
        return {"collision": w["collision"] * col, "length": w["length"] * length, "ik": w["ik"] * ik,
                "constraint": w["constraint"] * viol, "_violation": worst,
                "_ik_success": all(r.success for r in iks)}

    def solve(self, pr: Problem, goal_pos: np.ndarray, goal_rot: Rotation) -> PathResult:
        space = pr.space()
        n = control_count(pr.tcp_pos, pr.tcp_rot, goal_pos, goal_rot)
        n_int = n - 2
        # from the straight line; after the stage's first solve, SLSQP alone (ReKep warm-starts
        # from the last solution's control poses, which lie behind a hand that followed them:
        # here the path then turned back to them at each re-plan)
        ts = np.linspace(0, 1, n)[1:-1]
        sl = Slerp([0.0, 1.0], Rotation.from_quat([pr.tcp_rot.as_quat(), goal_rot.as_quat()]))
        x0 = np.concatenate([space.to_x(pr.tcp_pos + (goal_pos - pr.tcp_pos) * t, sl([t])[0]) for t in ts])

        def cost(x):
            return float(sum(v for k, v in self.terms(x, pr, space, goal_pos, goal_rot).items() if not k.startswith("_")))

        bounds = [(-1.0, 1.0)] * (6 * n_int)
        if self.last_x is None:
            g = dual_annealing(cost, bounds, x0=x0, maxfun=self.budget.path_maxfun, seed=self.seed, no_local_search=True)
            x0 = g.x if g.fun <= cost(x0) else x0
        r = minimize(cost, x0, method="SLSQP", bounds=bounds, options={"maxiter": self.budget.local_maxiter})
        x = np.clip(r.x, -1, 1)
        if cost(x) > cost(x0):  # never worse than where it started
            x = x0
        t = self.terms(x, pr, space, goal_pos, goal_rot)
        ok = t["_violation"] <= CONSTRAINT_TOLERANCE
        ps, rs = self._controls(x, pr, space, goal_pos, goal_rot)
        if ok:
            self.last_x = list(zip(ps[1:-1], rs[1:-1]))
        pos, rot = spline_path(ps, rs)
        return PathResult(pos, rot, bool(ok), float(cost(x)),
                          {k: (round(v, 5) if isinstance(v, float) else v) for k, v in t.items()} | {"controls": n})


def _T(p, m):
    T = np.eye(4)
    T[:3, :3] = m
    T[:3, 3] = p
    return T


def spline_path(ps: Sequence[np.ndarray], rs: Sequence[Rotation], step=OUTPUT_STEP) -> tuple[np.ndarray, Rotation]:
    """Waypoints through the control poses: a B-spline for the position, ``RotationSpline`` for the
    rotation, sampled at most ``step`` apart; the start excluded, the goal last (ReKep's
    ``spline_interpolate_poses``)."""
    ps = np.asarray(ps, float)
    quats = np.array([r.as_quat() for r in rs])
    for i in range(1, len(quats)):  # one hemisphere
        if quats[i] @ quats[i - 1] < 0:
            quats[i] = -quats[i]
    seg = np.linalg.norm(np.diff(ps, axis=0), axis=-1)
    ang = np.array([angle_between(rs[i], rs[i + 1]) for i in range(len(rs) - 1)])
    s = np.concatenate([[0.0], np.cumsum(np.maximum(seg / step[0], ang / step[1]) + 1e-6)])
    k = min(3, len(ps) - 1)
    pspline, rspline = make_interp_spline(s, ps, k=k), RotationSpline(s, Rotation.from_quat(quats))
    n = max(1, int(math.ceil(s[-1])))
    for _ in range(64):  # the spline's arc is longer than its chords: more samples until they are close enough
        ts = np.linspace(0.0, s[-1], n + 1)
        pos, rot = pspline(ts), rspline(ts)
        gap = np.linalg.norm(np.diff(pos, axis=0), axis=-1)
        turn = (rot[:-1].inv() * rot[1:]).magnitude()
        if gap.max() <= step[0] and turn.max() <= step[1]:
            break
        n += 1
    pos[-1] = ps[-1]
    return pos[1:], rot[1:]


__all__ = ["BACKTRACK_TOLERANCE", "CONSTRAINT_TOLERANCE", "PATH_WEIGHTS", "SUBGOAL_WEIGHTS", "IKResult", "PathResult",
           "PathSolver", "PoseSpace", "Problem", "Reachability", "Scene", "SolverBudget", "SubgoalResult",
           "SubgoalSolver", "dense_poses", "spline_path", "transform_keypoints", "violations"]

"""The long-horizon executor (DESIGN.md, "Execution"): a task's steps in order at 20 Hz.

Each step gets one keypoint pose (the mean of its final attention space). The step's motion
turns it into waypoints (:func:`step_motion`); a *reacher* drives the TCP from waypoint to
waypoint, and the gripper follows the step's mode:

- ``open_then_close``: open on the way (a back-off point ``APPROACH_BACKOFF`` before the keypoint
  along its approach axis, then the keypoint), closed once the keypoint is reached;
- ``closed``: closed throughout (pulling what is held, or pushing);
- ``release``: closed on the way (``RELEASE_HEIGHT`` above the keypoint, then the keypoint), open
  at the end.

A step stops as soon as its success predicate holds or its budget of control steps is spent.
Between steps the executor backs away safely (:func:`transition`): it lets go of what the arm
pulled before it reaches for something new (open, back off along the approach axis, rise), and
lifts what it carries before it carries it somewhere. Everything runs batched: each env follows
its own waypoints; an env whose step is over holds still.

Reachers: :class:`ActuatorReacher` (the learned transformer actuator), :class:`IKReacher` (the
scripted reference), and :class:`AutoReacher` (the actuator where the waypoint lies in the
attention space it was trained on, IK elsewhere; the report names what each step used).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Callable, Sequence

import torch

from roboseek_ms.tasks.attention import AttentionSpace
from roboseek_ms.tasks.steps import TaskStep
from roboseek_ms.utils.geometry import quat_to_matrix

log = logging.getLogger(__name__)

OPEN, CLOSED = 1.0, -1.0
APPROACH_BACKOFF = 0.08  # m before a grasp keypoint, along its approach axis
RELEASE_HEIGHT = 0.12  # m above a release keypoint
BACK_OFF = 0.12  # m back along the approach axis after letting go
RISE = 0.12  # m up after backing off
LIFT = 0.15  # m back along the approach axis (up, for a top grasp) before carrying
GRIP_STEPS = 12  # control steps for the gripper to close or open


@dataclass
class Waypoint:
    """A target of the TCP for all envs: ``pos`` [N, 3], ``quat`` [N, 4] (wxyz, world); the TCP is
    there within ``tol`` metres, or after ``max_steps``. ``hold`` > 0: stay ``hold`` steps (the
    gripper acts) instead of testing ``tol``."""

    pos: torch.Tensor
    quat: torch.Tensor
    gripper: float
    tol: float = 0.01
    max_steps: int = 50
    hold: int = 0


def approach_axis(quat: torch.Tensor) -> torch.Tensor:
    """The TCP's z axis (where the fingers point) of poses [N, 4] -> [N, 3]."""
    return quat_to_matrix(quat)[..., :, 2]


def step_motion(env, step: TaskStep, pos: torch.Tensor, quat: torch.Tensor) -> list[Waypoint]:
    """The waypoints of ``step`` for keypoint poses (pos [N, 3], quat [N, 4]): the step's own
    ``motion`` if it has one, else the default of its gripper mode (module docstring)."""
    if step.motion is not None:
        return list(step.motion(env, pos, quat))
    if step.gripper == "open_then_close":
        return [Waypoint(pos - APPROACH_BACKOFF * approach_axis(quat), quat, OPEN, 0.015, 50),
                Waypoint(pos, quat, OPEN, 0.006, 40),
                Waypoint(pos, quat, CLOSED, hold=GRIP_STEPS)]
    if step.gripper == "release":
        up = torch.tensor([0.0, 0.0, 1.0], device=pos.device)
        return [Waypoint(pos + RELEASE_HEIGHT * up, quat, CLOSED, 0.02, 50),
                Waypoint(pos, quat, CLOSED, 0.01, 40),
                Waypoint(pos, quat, OPEN, hold=GRIP_STEPS)]
    # closed: there and a moment more (what is pulled lags the fingers)
    return [Waypoint(pos, quat, CLOSED, 0.004, 80), Waypoint(pos, quat, CLOSED, hold=6)]


def transition(env, previous: TaskStep | None, step: TaskStep, quat_next: torch.Tensor | None = None) -> list[Waypoint]:
    """Safe moves between two steps, from where the TCP is now (module docstring); before a new
    grasp the TCP also turns, where it has risen, to the next keypoint's orientation
    ``quat_next``, so that the arm does not sweep through what it just let go of."""
    if previous is None:
        return []
    tcp = env.agent.tcp_pose
    p, q = tcp.p.clone(), tcp.q.clone()
    back = -approach_axis(q)
    up = torch.tensor([0.0, 0.0, 1.0], device=p.device)
    held = previous.gripper in ("open_then_close", "closed")
    if held and step.gripper == "open_then_close":  # let go, back away, rise, then reach anew
        w = [Waypoint(p, q, OPEN, hold=GRIP_STEPS // 2 + 2),
             Waypoint(p + BACK_OFF * back, q, OPEN, 0.02, 40),
             Waypoint(p + BACK_OFF * back + RISE * up, q, OPEN, 0.02, 40)]
        if quat_next is not None:
            w.append(Waypoint(p + BACK_OFF * back + RISE * up, quat_next.to(p.device), OPEN, 0.02, 40))
        return w
    if previous.gripper == "open_then_close" and step.gripper == "release":  # lift what is carried
        return [Waypoint(p + LIFT * back, q, CLOSED, 0.02, 40)]
    if previous.gripper == "release":  # away from what was put down
        w = [Waypoint(p + BACK_OFF * back, q, OPEN, 0.02, 40)]
        if step.gripper == "closed":
            w.append(Waypoint(p + BACK_OFF * back, q, CLOSED, hold=GRIP_STEPS // 2))
        return w
    return []


# ---------------------------------------------------------------------- reachers
class IKReacher:
    """The scripted reference: IK to the waypoint, then joint steps towards the solution."""

    name = "ik"

    def __init__(self, env):
        from roboseek_ms.execute.scripted import IKReachPolicy

        u = env.unwrapped
        self.policy = IKReachPolicy(u.robot_uids, u.agent.arm_delta_limit)
        rest = torch.as_tensor(u.agent.keyframes["rest"].qpos, dtype=torch.float64)[: self.policy.model.chain.dof]
        solve = self.policy.solve

        def solve_with_restart(qpos, key_pos, key_quat):
            # a far target can trap damped least squares in a local minimum: try from rest too
            q = solve(qpos, key_pos, key_quat)
            pe, re = self.policy.ik_position_error, self.policy.ik_rotation_error
            bad = (pe > 0.003) | (re > 0.03)
            if bad.any():
                q2 = solve(rest.expand_as(qpos).clone(), key_pos, key_quat)
                better = bad & (self.policy.ik_position_error + 0.1 * self.policy.ik_rotation_error < pe + 0.1 * re)
                q = torch.where(better[:, None], q2, q)
                self.policy.ik_position_error = torch.where(better, self.policy.ik_position_error, pe)
                self.policy.ik_rotation_error = torch.where(better, self.policy.ik_rotation_error, re)
            return q

        self.policy.solve = solve_with_restart

    def reset(self) -> None:
        self.policy._key = None

    def arm_action(self, env, pos: torch.Tensor, quat: torch.Tensor) -> torch.Tensor:
        pos_b, quat_b = to_base(env, pos, quat)
        return self.policy(env.agent.arm_qpos.cpu(), pos_b.cpu(), quat_b.cpu())[:, :-1]

    def covers(self, pos, quat) -> torch.Tensor:
        return torch.ones(pos.shape[0], dtype=torch.bool)


class ActuatorReacher:
    """The learned actuator: its inputs built from the arm's joints, the last action and the
    waypoint in the robot base frame. ``spaces``: the attention spaces it was trained on (for
    :class:`AutoReacher`)."""

    name = "actuator"

    def __init__(self, env, policy, spaces: Sequence[AttentionSpace] = ()):
        self.policy = policy
        self.n = policy.cfg.num_joints
        self.spaces = list(spaces)
        self.prev: torch.Tensor | None = None

    def reset(self) -> None:
        self.prev = None

    @torch.no_grad()
    def arm_action(self, env, pos: torch.Tensor, quat: torch.Tensor) -> torch.Tensor:
        pos_b, quat_b = to_base(env, pos, quat)
        q = env.agent.arm_qpos[:, : self.n].cpu().float()
        if self.prev is None or self.prev.shape[0] != q.shape[0]:
            self.prev = torch.zeros(q.shape[0], self.n)
        inputs = {"joint_sin": q.sin(), "joint_cos": q.cos(), "joint_pos": q, "prev_action": self.prev,
                  "keypoint_pose": torch.cat([pos_b, quat_b], -1).cpu().float()}
        a = self.policy.act(inputs, deterministic=True)[0].clamp(-1, 1)
        self.prev = a
        return a

    def covers(self, pos: torch.Tensor, quat: torch.Tensor) -> torch.Tensor:
        if not self.spaces:
            return torch.zeros(pos.shape[0], dtype=torch.bool)
        pos, quat = pos.cpu().float(), quat.cpu().float()
        return torch.stack([s.contains(pos, quat) for s in self.spaces]).any(0)


class AutoReacher:
    """The actuator for waypoints inside its training spaces, IK for the others (per env)."""

    name = "auto"

    def __init__(self, actuator: ActuatorReacher, ik: IKReacher):
        self.actuator, self.ik = actuator, ik
        self.last_used: torch.Tensor | None = None

    def reset(self) -> None:
        self.actuator.reset()
        self.ik.reset()

    def arm_action(self, env, pos, quat) -> torch.Tensor:
        pb, qb = to_base(env, pos, quat)
        use = self.actuator.covers(pb, qb)
        a_act = self.actuator.arm_action(env, pos, quat)
        a_ik = self.ik.arm_action(env, pos, quat)
        self.last_used = use
        return torch.where(use[:, None], a_act, a_ik)

    def covers(self, pos, quat) -> torch.Tensor:
        return torch.ones(pos.shape[0], dtype=torch.bool)


def to_base(env, pos: torch.Tensor, quat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """World poses -> the robot base frame."""
    from mani_skill.utils.structs.pose import Pose

    base = env.agent.robot.pose
    local = base.inv() * Pose.create_from_pq(p=pos.to(base.p.device), q=quat.to(base.p.device))
    return local.p, local.q


def make_reacher(env, kind: str = "auto", policy=None, spaces: Sequence[AttentionSpace] = ()):
    """``ik``, ``actuator`` (``policy`` required) or ``auto``."""
    if kind == "ik":
        return IKReacher(env)
    if kind not in ("actuator", "auto"):
        raise ValueError(f"unknown reacher {kind!r}; valid: ['auto', 'actuator', 'ik']")
    if policy is None:
        raise ValueError(f"reacher {kind!r} needs an actuator policy")
    act = ActuatorReacher(env, policy, spaces)
    return act if kind == "actuator" else AutoReacher(act, IKReacher(env))


# ---------------------------------------------------------------------- running
@dataclass
class StepOutcome:
    name: str
    success: list[bool]
    steps: list[int]
    reward: list[float]
    keypoint_pos: list[list[float]]
    actuator_fraction: float | None = None
    """With the auto reacher: the share of control steps the learned actuator drove."""


def run_waypoints(env, waypoints: list[Waypoint], reacher, active: torch.Tensor, budget: int,
                  success: Callable | None = None, on_step: Callable | None = None) -> dict:
    """Drive every active env through ``waypoints``; an env stops when ``success(env)`` holds,
    at its last waypoint, or after ``budget`` control steps. Returns per-env ``steps`` and
    ``done``."""
    u = env.unwrapped
    n = u.num_envs
    dev = u.device
    seg = torch.zeros(n, dtype=torch.long)
    in_seg = torch.zeros(n, dtype=torch.long)
    steps = torch.zeros(n, dtype=torch.long)
    running = active.clone().cpu()
    used_actuator = torch.zeros(n)
    if not waypoints:
        return {"steps": steps, "succeeded": torch.zeros(n, dtype=torch.bool), "actuator_steps": used_actuator}
    succeeded = torch.zeros(n, dtype=torch.bool)
    reacher.reset()
    hold_grip = torch.full((n,), OPEN)
    last = len(waypoints) - 1
    while running.any():
        idx = seg.clamp(max=last)
        pos = torch.stack([waypoints[int(i)].pos[e] for e, i in enumerate(idx.tolist())]).to(dev)
        quat = torch.stack([waypoints[int(i)].quat[e] for e, i in enumerate(idx.tolist())]).to(dev)
        grip = torch.tensor([waypoints[int(i)].gripper for i in idx.tolist()])
        arm = reacher.arm_action(u, pos, quat).cpu().float()
        if isinstance(reacher, AutoReacher) and reacher.last_used is not None:
            used_actuator += (reacher.last_used.cpu() & running).float()
        hold_grip = torch.where(running, grip, hold_grip)
        arm = torch.where(running[:, None], arm, torch.zeros_like(arm))
        action = torch.cat([arm, hold_grip[:, None]], -1)
        env.step(action.to(dev) if u.gpu_sim_enabled else action)
        steps += running.long()
        in_seg += running.long()
        if on_step is not None:
            on_step()
        if success is not None:
            succeeded |= success(u).cpu().bool() & running
        tcp = u.agent.tcp_pose.p.cpu()
        reached = torch.zeros(n, dtype=torch.bool)
        for e in torch.nonzero(running)[:, 0].tolist():
            w = waypoints[int(idx[e])]
            if w.hold > 0:
                reached[e] = in_seg[e] >= w.hold
            else:
                reached[e] = bool(torch.linalg.norm(tcp[e] - w.pos[e].cpu()) <= w.tol) or in_seg[e] >= w.max_steps
        seg = torch.where(reached & running, seg + 1, seg)
        in_seg = torch.where(reached, torch.zeros_like(in_seg), in_seg)
        running &= ~succeeded & (seg <= last) & (steps < budget)
    return {"steps": steps, "succeeded": succeeded, "actuator_steps": used_actuator}


def run_step(env, step: TaskStep, pos: torch.Tensor, quat: torch.Tensor, reacher, previous: TaskStep | None = None,
             active: torch.Tensor | None = None, on_step: Callable | None = None) -> StepOutcome:
    """One step: the safe transition from ``previous``, then the step's motion to the keypoint
    (pos [N, 3], quat [N, 4], world), stopping on the success predicate or the budget."""
    u = env.unwrapped
    n = u.num_envs
    active = torch.ones(n, dtype=torch.bool) if active is None else active.cpu().bool()
    pre = transition(u, previous, step, quat)
    if pre:
        run_waypoints(env, pre, reacher, active, budget=sum(w.hold or w.max_steps for w in pre), on_step=on_step)
    r = run_waypoints(env, step_motion(u, step, pos.to(u.device), quat.to(u.device)), reacher, active,
                      budget=step.budget, success=step.success, on_step=on_step)
    ok = step.success(u).cpu().bool() | r["succeeded"]
    frac = None
    if isinstance(reacher, AutoReacher):
        frac = float(r["actuator_steps"].sum() / r["steps"].sum().clamp(min=1))
    return StepOutcome(step.name, ok.tolist(), r["steps"].tolist(), step.reward(u).cpu().float().tolist(),
                       pos.cpu().tolist(), frac)


# ---------------------------------------------------------------------- keypoints
@dataclass
class KeypointSource:
    """Where the executor's keypoint of a step comes from when the step starts: the env's
    keypoint of the step (what perception sees of the scene), plus ``residuals[step]`` (a position
    offset in the keypoint's frame, learned by CEM), plus Gaussian noise of ``noise_std`` metres
    per axis (perception error; drawn from ``generator``)."""

    residuals: dict[str, Sequence[float]] = field(default_factory=dict)
    noise_std: float = 0.0
    generator: torch.Generator | None = None

    def __call__(self, env, step: TaskStep) -> tuple[torch.Tensor, torch.Tensor]:
        from roboseek_ms.tasks.steps import step_keypoint_pose

        p, q = step_keypoint_pose(env, step)
        p, q = p.cpu().float(), q.cpu().float()
        if step.name in self.residuals:
            d = torch.as_tensor(self.residuals[step.name], dtype=torch.float32).reshape(1, 3, 1)
            p = p + (quat_to_matrix(q) @ d)[..., 0]
        if self.noise_std > 0:
            p = p + torch.randn(p.shape, generator=self.generator) * self.noise_std
        return p, q


def execute_task(env, keypoints: Callable | None = None, reacher=None, steps: Sequence[str] | None = None,
                 on_step: Callable | None = None) -> dict:
    """Run the task's steps in order (all, or the names in ``steps``) from the env's current
    state. ``keypoints(env, step) -> (pos [N, 3], quat [N, 4])`` is asked when each step starts
    (default: the env's own keypoints). Returns per-step outcomes and the env's final info."""
    u = env.unwrapped
    keypoints = keypoints or KeypointSource()
    reacher = reacher or IKReacher(env)
    todo = list(u.task_steps) if steps is None else [u.step_by_name(s) for s in steps]
    outcomes, previous = [], None
    if steps is not None and todo and todo[0] is not u.task_steps[0]:
        previous = u.task_steps[[s.name for s in u.task_steps].index(todo[0].name) - 1]
    for step in todo:
        pos, quat = keypoints(u, step)
        outcomes.append(run_step(env, step, pos, quat, reacher, previous, on_step=on_step))
        previous = step
    info = u.get_info()
    # a step's success is its predicate when it ended (a grasp no longer holds once released)
    return {"steps": outcomes, "success": info["success"].cpu().bool().tolist(),
            "step_success": {o.name: o.success for o in outcomes},
            "step_index": info["step_index"].cpu().tolist(), "elapsed_steps": int(u.elapsed_steps.max())}

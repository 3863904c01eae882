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
from roboseek_ms.utils.geometry import quat_angle, quat_slerp, quat_to_matrix

log = logging.getLogger(__name__)

OPEN, CLOSED = 1.0, -1.0
APPROACH_BACKOFF = 0.08  # m before a grasp keypoint, along its approach axis
RELEASE_HEIGHT = 0.12  # m above a release keypoint
BACK_OFF = 0.05  # m back along the approach axis after letting go (a horizontal grasp of the
# Gen3 is reachable only low and far out: it cannot back far away holding its orientation)
RISE = 0.12  # m up after backing off, turning on the way to the next grasp's orientation
LIFT = 0.15  # m back along the approach axis (up, for a top grasp) before carrying
GRIP_STEPS = 12  # control steps for the gripper to close or open
SIDE_GRASP_ANGLE = 0.5  # rad: a released grasp whose approach is this far off top-down is a side grasp
SIDE_RISE = 0.10  # m up, holding the orientation, after backing off a side grasp
TURN_PIECES = 6  # ... then the turn to the next grasp's orientation, in place, in this many pieces
APPROACH_PIECES = 4  # the last APPROACH_BACKOFF before a grasp goes along the axis in this many pieces
FREE_SPACE_PIECE = 0.08  # m: free-space moves go along a line, in pieces of at most this


@dataclass
class Waypoint:
    """A target of the TCP for all envs: ``pos`` [N, 3], ``quat`` [N, 4] (wxyz, world); the TCP is
    there within ``tol`` metres and ``rot_tol`` radians, or after ``max_steps``. ``hold`` > 0:
    stay ``hold`` steps (the gripper acts) instead."""

    pos: torch.Tensor
    quat: torch.Tensor
    gripper: float
    tol: float = 0.01
    max_steps: int = 50
    hold: int = 0
    rot_tol: float = 0.15
    via: bool = False
    """A via point: dropped where the reacher finds it out of the arm's reach."""
    relative: bool = False
    """``pos`` is an offset from where the TCP is when the waypoint begins (a turn in place, or a
    rise from wherever the via points before it got to)."""


def approach_axis(quat: torch.Tensor) -> torch.Tensor:
    """The TCP's z axis (where the fingers point) of poses [N, 4] -> [N, 3]."""
    return quat_to_matrix(quat)[..., :, 2]


def step_motion(env, step: TaskStep, pos: torch.Tensor, quat: torch.Tensor) -> list[Waypoint]:
    """The waypoints of ``step`` for keypoint poses (pos [N, 3], quat [N, 4]): the step's own
    ``motion`` if it has one, else the default of its gripper mode (module docstring)."""
    if step.motion is not None:
        return list(step.motion(env, pos, quat))
    if step.gripper == "open_then_close":
        # to the back-off point (from far, often with a large turn), then in along the approach
        # axis in pieces: a reacher that moves in joint space would otherwise cut the corner and
        # come down on what it is to grasp
        start = pos - APPROACH_BACKOFF * approach_axis(quat)
        line = [Waypoint(start + (pos - start) * (i / APPROACH_PIECES), quat, OPEN, 0.008, 20)
                for i in range(1, APPROACH_PIECES)]
        return [Waypoint(start, quat, OPEN, 0.015, 90), *line,
                Waypoint(pos, quat, OPEN, 0.006, 40),
                Waypoint(pos, quat, CLOSED, hold=GRIP_STEPS)]
    if step.gripper == "release":
        up = torch.tensor([0.0, 0.0, 1.0], device=pos.device)
        return [Waypoint(pos + RELEASE_HEIGHT * up, quat, CLOSED, 0.02, 50),
                Waypoint(pos, quat, CLOSED, 0.01, 40),
                Waypoint(pos, quat, OPEN, hold=GRIP_STEPS)]
    # closed: there and a moment more (what is pulled lags the fingers)
    return [Waypoint(pos, quat, CLOSED, 0.004, 80), Waypoint(pos, quat, CLOSED, hold=6)]


def transition(env, previous: TaskStep | None, step: TaskStep, pos_next: torch.Tensor | None = None,
               quat_next: torch.Tensor | None = None) -> list[Waypoint]:
    """Safe moves between two steps, from where the TCP is now (module docstring): before a new
    grasp the TCP turns, while it rises, to the next keypoint's orientation ``quat_next``, so
    that the arm does not sweep through what it just let go of; what is carried to a release
    keypoint ``pos_next`` is first lifted straight up to the height it will travel at."""
    if previous is None:
        return []
    tcp = env.agent.tcp_pose
    p, q = tcp.p.clone(), tcp.q.clone()
    back = -approach_axis(q)
    up = torch.tensor([0.0, 0.0, 1.0], device=p.device)
    held = previous.gripper in ("open_then_close", "closed")
    if held and step.gripper == "open_then_close":  # let go, back away, rise, then reach anew
        w = [Waypoint(p, q, OPEN, hold=GRIP_STEPS // 2 + 2)]
        q_end = quat_next.to(p.device) if quat_next is not None else q
        b = p + BACK_OFF * back
        w.append(Waypoint(b, q, OPEN, 0.015, 30))
        side = torch.acos((-back * -up).sum(-1).clamp(-1, 1)) > SIDE_GRASP_ANGLE
        if not bool(side.any()):
            return w + interpolate(b, q, b + RISE * up, q_end, OPEN, pieces=3)
        # a side grasp (a drawer handle, pulled out): the arm turns the hand only once it has
        # risen clear, in place and in small pieces. The Gen3 holds a horizontal grasp only low
        # and far out; a turn solved on the way up flips its wrist, and the flip swept the hand
        # through the drawer's front (measured: 2 of 3 pushed drawers). Where it cannot rise
        # the full SIDE_RISE it turns where it got to.
        zero = torch.zeros_like(p)
        w += [Waypoint(b + SIDE_RISE * up * (i / 4), q, OPEN, 0.01, 15, via=True) for i in range(1, 5)]
        w += [Waypoint(zero, quat_slerp(q, q_end, i / TURN_PIECES), OPEN, 0.02, 20, via=i < TURN_PIECES, relative=True)
              for i in range(1, TURN_PIECES + 1)]
        return w + [Waypoint(zero + (RISE - SIDE_RISE) * up, q_end, OPEN, 0.02, 30, relative=True)]
    if previous.gripper == "open_then_close" and step.gripper == "release":  # lift what is carried
        lift = p + LIFT * back
        if pos_next is not None:  # up to the travel height over the release point
            lift = torch.cat([lift[:, :2], torch.maximum(lift[:, 2:], pos_next[:, 2:].to(p.device) + RELEASE_HEIGHT)], -1)
        return interpolate(p, q, lift, q, CLOSED, pieces=2)
    if previous.gripper == "release":  # away from what was put down
        w = [Waypoint(p + BACK_OFF * back, q, OPEN, 0.02, 40)]
        if step.gripper == "closed":
            w.append(Waypoint(p + BACK_OFF * back, q, CLOSED, hold=GRIP_STEPS // 2))
        return w
    return []


def interpolate(p0, q0, p1, q1, gripper: float, pieces: int = 3, tol: float = 0.02, max_steps: int = 30) -> list[Waypoint]:
    """Waypoints along the straight line p0 -> p1 with the orientation slerped q0 -> q1, so that
    a reacher that moves in joint space keeps close to the line."""
    return [Waypoint(p0 + (p1 - p0) * (i / pieces), quat_slerp(q0, q1, i / pieces), gripper, tol, max_steps,
                     via=i < pieces) for i in range(1, pieces + 1)]


# ---------------------------------------------------------------------- reachers
class IKReacher:
    """The scripted reference: IK to the waypoint, then joint steps towards the solution."""

    name = "ik"
    JUMP = 0.5
    """rad: a plain IK solution that moves any joint further than this is checked against the
    solutions continued along the line and from other starts, and the nearest valid one wins."""
    VIA_JUMP = 1.5
    """rad: a via point whose solution moves a joint further than this is dropped (a turn of the
    hand by 15 degrees near the Gen3's elbow limit takes up to about 1.4 rad)."""

    def __init__(self, env, gain: float = 0.7):
        from roboseek_ms.execute.scripted import IKReachPolicy

        u = env.unwrapped
        # a gain below 1 keeps the loop stable under proxy-real's one-step control delay
        self.policy = IKReachPolicy(u.robot_uids, u.agent.arm_delta_limit, gain=gain)
        rest = torch.as_tensor(u.agent.keyframes["rest"].qpos, dtype=torch.float64)[: self.policy.model.chain.dof]
        model = self.policy.model
        lower, upper = model.lower, model.upper
        full_turn = (upper - lower) >= 2 * torch.pi - 1e-6

        def path_dip(qpos, q):
            """[B, K]: how far (m) any link dips, on the joint-space line qpos -> q, below the lower
            of its heights at the two ends, or below the table top (z = 0)."""
            b, k, dof = q.shape
            ts = torch.linspace(0.0, 1.0, 9, dtype=torch.float64)
            path = qpos[:, None, None] + (q[:, :, None] - qpos[:, None, None]) * ts[None, None, :, None]
            links = model.chain.forward(path.reshape(-1, dof), all_links=True)
            z = torch.stack([t[:, 2, 3] for name, t in links.items() if name != model.chain.root], -1)
            z = z.reshape(b, k, len(ts), -1)
            floor = torch.minimum(torch.minimum(z[:, :, :1], z[:, :, -1:]), torch.zeros(()) + 1.0).clamp(min=0.0)
            return (floor - z).clamp(min=0).amax((-1, -2))

        def solve_clear(qpos, key_pos, key_quat):
            # several IK solutions (continued along the line from where the TCP is, so that it
            # stays on the arm's branch; from the rest pose; from perturbed starts), then the
            # valid one whose joint-space path keeps every link out of the table and out of a
            # dip below its two ends (a flipped wrist sweeps the hand down through the table),
            # nearest to where the arm is
            from roboseek_ms.agents.kinematics import homogeneous, solve_ik
            from roboseek_ms.utils.geometry import matrix_to_quat

            qpos = qpos.double()
            b, dof = qpos.shape
            goal = homogeneous(quat_to_matrix(key_quat.double()), key_pos.double())
            # first the plain solve from where the arm is; kept where it is valid and its path clear
            q1, pe1, re1 = solve_ik(model.chain, goal, qpos, lower, upper, iters=100)
            d = q1 - qpos
            q1 = torch.where(full_turn, (qpos + torch.atan2(torch.sin(d), torch.cos(d))).clamp(lower, upper), q1)
            # ... and where it stays near: a solve that jumps far in joint space for a short move
            # has flipped to another branch, and the flip sweeps the hand through the scene
            keep = ((pe1 < 0.003) & (re1 < 0.03) & (path_dip(qpos, q1[:, None])[:, 0] < 0.01)
                    & ((q1 - qpos).abs().amax(-1) <= self.JUMP))
            if keep.all():
                self.policy.ik_position_error, self.policy.ik_rotation_error = pe1, re1
                return q1
            tcp = model.chain.forward(qpos)
            p0, q0w = tcp[:, :3, 3], matrix_to_quat(tcp[:, :3, :3])
            q = qpos
            for t in (0.2, 0.4, 0.6, 0.8):
                g = homogeneous(quat_to_matrix(quat_slerp(q0w, key_quat.double(), t)), p0 + (key_pos.double() - p0) * t)
                q, _, _ = solve_ik(model.chain, g, q, lower, upper, iters=40)
            gen = torch.Generator().manual_seed(0)  # the same perturbations every solve: a trial
            # does not depend on what the reacher solved before it
            starts = [q, rest.expand(b, dof)] + [
                (base + torch.randn(b, dof, generator=gen, dtype=torch.float64) * 0.5).clamp(lower, upper)
                for base in (qpos, rest) for _ in range(3)]
            k = len(starts)
            qs, pes, res = solve_ik(model.chain, goal.repeat_interleave(k, 0), torch.stack(starts, 1).reshape(b * k, dof),
                                    lower, upper, iters=100)
            qs, pes, res = qs.reshape(b, k, dof), pes.reshape(b, k), res.reshape(b, k)
            d = qs - qpos[:, None]
            qs = torch.where(full_turn, (qpos[:, None] + torch.atan2(torch.sin(d), torch.cos(d))).clamp(lower, upper), qs)
            qs, pes, res = torch.cat([q1[:, None], qs], 1), torch.cat([pe1[:, None], pes], 1), torch.cat([re1[:, None], res], 1)
            ok = (pes < 0.003) & (res < 0.03)
            dip = path_dip(qpos, qs)
            score = torch.where(ok, (qs - qpos[:, None]).abs().sum(-1) + 100.0 * dip, 1e3 + pes * 1e3 + res * 1e2)
            best = torch.where(keep, torch.zeros_like(score[:, 0], dtype=torch.long), score.argmin(1))
            sel = torch.arange(b)
            pe, re, q = pes[sel, best], res[sel, best], qs[sel, best]
            # a via point is local: one the arm reaches only far away in joint space (another
            # branch: the flip sweeps the hand through the scene) or not at all is dropped, and
            # the arm stays where it is
            via = self._via if self._via is not None and self._via.shape[0] == b else torch.zeros(b, dtype=torch.bool)
            drop = via & ((pe >= 0.003) | (re >= 0.03) | ((q - qpos).abs().amax(-1) > self.VIA_JUMP))
            self.policy.ik_position_error = torch.where(drop, torch.full_like(pe, float("inf")), pe)
            self.policy.ik_rotation_error = re
            return torch.where(drop[:, None], qpos, q)

        self.policy.solve = solve_clear
        self._via: torch.Tensor | None = None

    def reset(self) -> None:
        self.policy._key = None

    def set_via(self, via: torch.Tensor | None) -> None:
        """[N] bool: which envs' current targets are via points (see :class:`Waypoint`)."""
        self._via = None if via is None else via.cpu().bool()

    @property
    def unreachable(self) -> torch.Tensor | None:
        """[N] bool: the last target's IK solution misses it (by 5 mm or 0.05 rad)."""
        pe, re = self.policy.ik_position_error, self.policy.ik_rotation_error
        return None if pe is None else (pe > 0.005) | (re > 0.05)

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
        tcp = env.agent.tcp_pose
        tcp_pb, tcp_qb = to_base(env, tcp.p, tcp.q)
        inputs = {"joint_sin": q.sin(), "joint_cos": q.cos(), "joint_pos": q, "prev_action": self.prev,
                  "keypoint_pose": torch.cat([pos_b, quat_b], -1).cpu().float(),
                  "tcp_pose": torch.cat([tcp_pb, tcp_qb], -1).cpu().float()}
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

    @property
    def unreachable(self):
        return self.ik.unreachable

    def set_via(self, via: torch.Tensor | None) -> None:
        self.ik.set_via(via)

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
    reach_gap: list[float] | None = None
    """Per env, metres: how far the TCP stayed from the step's keypoint. The closest it came
    during the motion; for a grasp at least where it ended once the fingers closed, and at least
    how far the object's keypoint moved from where it was when the motion began. A keypoint
    inside what is grasped or pushed stops the hand short of it; one off the centre of a handle,
    along the closing axis, gets the hand shoved (measured: 15 mm for a 2 cm offset), and one off
    a banana gets the banana shoved into the hand (19.6 mm for 2 cm), while the grasp still
    holds. The task reward barely sees any of these, CEM's objective counts this."""


def run_waypoints(env, waypoints: list[Waypoint], reacher, active: torch.Tensor, budget: int,
                  success: Callable | None = None, on_step: Callable | None = None,
                  success_key: str | None = None) -> dict:
    """Drive every active env through ``waypoints``; an env stops when ``success(env)`` holds,
    at its last waypoint, or after ``budget`` control steps. ``success_key``: the key of the
    step info that holds the same predicate (a task's ``evaluate`` computes every step's), read
    instead of asking ``success`` anew. Returns per-env ``steps`` and ``done``."""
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
    anchor = torch.zeros(n, 3)  # per env: the TCP where its current relative waypoint began
    last = len(waypoints) - 1
    while running.any():
        idx = seg.clamp(max=last)
        starting = (in_seg == 0) & running
        if starting.any() and any(waypoints[int(idx[e])].relative for e in torch.nonzero(starting)[:, 0].tolist()):
            tcp_now = u.agent.tcp_pose.p.cpu()
            for e in torch.nonzero(starting)[:, 0].tolist():
                if waypoints[int(idx[e])].relative:
                    anchor[e] = tcp_now[e]
        pos = torch.stack([waypoints[int(i)].pos[e].cpu() + (anchor[e] if waypoints[int(i)].relative else 0.0)
                           for e, i in enumerate(idx.tolist())]).to(dev)
        quat = torch.stack([waypoints[int(i)].quat[e] for e, i in enumerate(idx.tolist())]).to(dev)
        grip = torch.tensor([waypoints[int(i)].gripper for i in idx.tolist()])
        via_now = torch.tensor([waypoints[int(i)].via for i in idx.tolist()])
        if hasattr(reacher, "set_via"):
            reacher.set_via(via_now)
        arm = reacher.arm_action(u, pos, quat).cpu().float()
        unreachable = getattr(reacher, "unreachable", None)
        skip = torch.zeros(n, dtype=torch.bool)
        if unreachable is not None:
            skip = via_now & unreachable.cpu() & running
        if isinstance(reacher, AutoReacher) and reacher.last_used is not None:
            used_actuator += (reacher.last_used.cpu() & running).float()
        hold_grip = torch.where(running, grip, hold_grip)
        arm = torch.where(running[:, None], arm, torch.zeros_like(arm))
        action = torch.cat([arm, hold_grip[:, None]], -1)
        info = env.step(action.to(dev) if u.gpu_sim_enabled else action)[-1]
        steps += running.long()
        in_seg += running.long()
        if on_step is not None:
            on_step()
        if success is not None:
            now = info.get(success_key) if success_key is not None and isinstance(info, dict) else None
            succeeded |= (success(u) if now is None else now).cpu().bool() & running
        tcp = u.agent.tcp_pose
        tcp_p, tcp_q = tcp.p.cpu(), tcp.q.cpu()
        reached = torch.zeros(n, dtype=torch.bool)
        for e in torch.nonzero(running)[:, 0].tolist():
            w = waypoints[int(idx[e])]
            if w.hold > 0:
                reached[e] = in_seg[e] >= w.hold
            else:
                there = bool(torch.linalg.norm(tcp_p[e] - pos[e].cpu()) <= w.tol)
                turned = float(quat_angle(tcp_q[e], w.quat[e].cpu().to(tcp_q.dtype))) <= w.rot_tol
                reached[e] = (there and turned) or in_seg[e] >= w.max_steps or bool(skip[e])
        seg = torch.where(reached & running, seg + 1, seg)
        in_seg = torch.where(reached, torch.zeros_like(in_seg), in_seg)
        running &= ~succeeded & (seg <= last) & (steps < budget)
    return {"steps": steps, "succeeded": succeeded, "actuator_steps": used_actuator}


def free_space_path(p: torch.Tensor, q: torch.Tensor, to: Waypoint) -> list[Waypoint]:
    """Via waypoints from the TCP pose (p [N, 3], q [N, 4]) to just before ``to``, in pieces of at
    most ``FREE_SPACE_PIECE``: level at the TCP's height to above ``to`` (turning on the way),
    then down, where ``to`` lies lower; else along the straight line. Nothing for a short move.
    Going level first keeps the hand off what stands between (a drawer front it let go of)."""
    drop = float((p[:, 2] - to.pos[:, 2].to(p)).max())
    if drop > 0.02:
        above = torch.cat([to.pos[:, :2].to(p), p[:, 2:]], -1)
        legs = [(p, q, above, to.quat), (above, to.quat, to.pos, to.quat)]
    else:
        legs = [(p, q, to.pos, to.quat)]
    out = []
    for a, qa, b, qb in legs:
        n = int(torch.ceil(torch.linalg.norm(b - a, dim=-1).max() / FREE_SPACE_PIECE).clamp(min=1))
        out += interpolate(a, qa, b, qb, to.gripper, n)
    if float(torch.linalg.norm(to.pos.to(p) - p, dim=-1).max()) <= FREE_SPACE_PIECE:
        return []
    return out[:-1]  # ``to`` itself is the motion's own first waypoint


def run_step(env, step: TaskStep, pos: torch.Tensor, quat: torch.Tensor, reacher, previous: TaskStep | None = None,
             active: torch.Tensor | None = None, on_step: Callable | None = None) -> StepOutcome:
    """One step: the safe transition from ``previous``, then the step's motion to the keypoint
    (pos [N, 3], quat [N, 4], world), stopping on the success predicate or the budget."""
    u = env.unwrapped
    n = u.num_envs
    active = torch.ones(n, dtype=torch.bool) if active is None else active.cpu().bool()
    pre = transition(u, previous, step, pos, quat)
    if pre:
        run_waypoints(env, pre, reacher, active, budget=sum(w.hold or w.max_steps for w in pre), on_step=on_step)
    motion = step_motion(u, step, pos.to(u.device), quat.to(u.device))
    # between steps, through the free space to the first waypoint along lines rather than the
    # reacher's own path (from the rest pose, where a task starts, the direct path is clear)
    if previous is not None:
        go = free_space_path(u.agent.tcp_pose.p.clone(), u.agent.tcp_pose.q.clone(), motion[0])
        if go:
            run_waypoints(env, go, reacher, active, budget=sum(w.max_steps for w in go), on_step=on_step)
    target = pos.to(u.device)

    def miss() -> torch.Tensor:
        return torch.linalg.norm(u.agent.tcp_pose.p - target, dim=-1).cpu().float()

    gap = miss()
    grasp = step.gripper == "open_then_close"
    if grasp:  # where the object's keypoint is before the hand gets to it
        from roboseek_ms.tasks.steps import step_keypoint_pose

        held_from = step_keypoint_pose(u, step)[0].clone()

    def track():
        torch.minimum(gap, miss(), out=gap)
        if on_step is not None:
            on_step()

    r = run_waypoints(env, motion, reacher, active, budget=step.budget, success=step.success, on_step=track,
                      success_key=f"step_success/{step.name}")
    if grasp:  # where the hand ended once the fingers closed, and how far they shoved the object
        shove = torch.linalg.norm(step_keypoint_pose(u, step)[0] - held_from, dim=-1).cpu().float()
        gap = torch.maximum(torch.maximum(gap, miss()), shove)
    ok = step.success(u).cpu().bool() | r["succeeded"]
    frac = None
    if isinstance(reacher, AutoReacher):
        frac = float(r["actuator_steps"].sum() / r["steps"].sum().clamp(min=1))
    return StepOutcome(step.name, ok.tolist(), r["steps"].tolist(), step.reward(u).cpu().float().tolist(),
                       pos.cpu().tolist(), frac, gap.tolist())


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

"""How the TCP moves through a step: waypoints, the default motion of each gripper mode, the safe
moves between steps and free-space paths (DESIGN.md, "Execution").

Everything here is a function of poses the robot itself knows (the step's keypoint, where its TCP
is by its own forward kinematics, what earlier steps of the episode did), never of the simulator's
state, so the same motion runs in the sim world and in the proxy-real world. A task whose step
needs another motion (a push, a pour, a stroke) gives the step a ``motion`` built from these
pieces.

Gripper modes:

- ``open_then_close``: open on the way (a back-off point ``APPROACH_BACKOFF`` before the keypoint
  along its approach axis, then the keypoint), closed once the keypoint is reached;
- ``closed``: closed throughout (pulling what is held, or pushing);
- ``release``: closed on the way (``RELEASE_HEIGHT`` above the keypoint, then the keypoint), open
  at the end.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from roboseek_ms.utils.geometry import axis_angle_to_quat, matrix_to_quat, quat_mul, quat_slerp, quat_to_matrix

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
STALL_GAIN = 0.002  # m: a stalling waypoint's TCP that gains less than this on its target is blocked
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
    grasp: bool = False
    """A closing hold that ends as soon as the fingers stop closing (something is held), by the
    robot's own gripper reading; ``hold`` is then the most it waits."""
    stall: int = 0
    """> 0: a push's end, past where what is pushed stops: the waypoint ends once the TCP (own FK)
    has come no closer than ``STALL_GAIN`` for this many control steps (it is blocked there)."""


def approach_axis(quat: torch.Tensor) -> torch.Tensor:
    """The TCP's z axis (where the fingers point) of poses [N, 4] -> [N, 3]."""
    return quat_to_matrix(quat)[..., :, 2]


def step_motion(step, pos: torch.Tensor, quat: torch.Tensor, memory: dict | None = None) -> list[Waypoint]:
    """The waypoints of ``step`` for keypoint poses (pos [N, 3], quat [N, 4]): the step's own
    ``motion(pos, quat, memory)`` if it has one, else the default of its gripper mode (module
    docstring). ``memory``: what the episode's earlier steps did (:class:`StepRecord` by name)."""
    if step.motion is not None:
        return list(step.motion(pos, quat, memory or {}))
    if step.gripper == "open_then_close":
        # to the back-off point (from far, often with a large turn), then in along the approach
        # axis in pieces: a reacher that moves in joint space would otherwise cut the corner and
        # come down on what it is to grasp
        start = pos - APPROACH_BACKOFF * approach_axis(quat)
        line = [Waypoint(start + (pos - start) * (i / APPROACH_PIECES), quat, OPEN, 0.008, 20)
                for i in range(1, APPROACH_PIECES)]
        return [Waypoint(start, quat, OPEN, 0.015, 90), *line,
                Waypoint(pos, quat, OPEN, 0.006, 40),
                Waypoint(pos, quat, CLOSED, hold=GRIP_STEPS, grasp=True)]
    if step.gripper == "release":
        up = torch.tensor([0.0, 0.0, 1.0], device=pos.device)
        return [Waypoint(pos + RELEASE_HEIGHT * up, quat, CLOSED, 0.02, 50),
                Waypoint(pos, quat, CLOSED, 0.01, 40),
                Waypoint(pos, quat, OPEN, hold=GRIP_STEPS)]
    # closed: there and a moment more (what is pulled lags the fingers)
    return [Waypoint(pos, quat, CLOSED, 0.004, 80), Waypoint(pos, quat, CLOSED, hold=6)]


def interpolate(p0, q0, p1, q1, gripper: float, pieces: int = 3, tol: float = 0.02, max_steps: int = 30) -> list[Waypoint]:
    """Waypoints along the straight line p0 -> p1 with the orientation slerped q0 -> q1, so that
    a reacher that moves in joint space keeps close to the line."""
    return [Waypoint(p0 + (p1 - p0) * (i / pieces), quat_slerp(q0, q1, i / pieces), gripper, tol, max_steps,
                     via=i < pieces) for i in range(1, pieces + 1)]


def line(p0: torch.Tensor, p1: torch.Tensor, quat: torch.Tensor, gripper: float, piece: float, tol: float = 0.01,
         max_steps: int = 25) -> list[Waypoint]:
    """Waypoints along p0 -> p1 (excluding p0, including p1) in pieces of at most ``piece`` metres,
    holding ``quat``: a joint-space move to the far end would leave the line on the way."""
    n = int(torch.ceil(torch.linalg.norm(p1 - p0, dim=-1).max() / piece).clamp(min=1))
    return [Waypoint(p0 + (p1 - p0) * (i / n), quat, gripper, tol, max_steps) for i in range(1, n + 1)]


ARC_PIECE = 0.17  # rad (about 10 degrees): a pull along an arc goes in pieces of at most this


def arc(p0: torch.Tensor, q0: torch.Tensor, p1: torch.Tensor, q1: torch.Tensor, gripper: float,
        piece: float = ARC_PIECE, tol: float = 0.01, max_steps: int = 25) -> list[Waypoint]:
    """Waypoints (excluding the start, including the end) along the circular arc that carries the
    pose (p0 [N, 3], q0 [N, 4]) rigidly to (p1, q1): the rotation q1 q0^-1 about its own axis
    through the centre that maps p0 to p1, in pieces of at most ``piece`` rad. What the hand
    holds turns with it (a door about its hinge, pulled by its handle). The centre is the point
    of that axis nearest p0 along the axis; a rotation of almost nothing is a straight line."""
    R0, R1 = quat_to_matrix(q0), quat_to_matrix(q1)
    R = R1 @ R0.transpose(-1, -2)
    dq = matrix_to_quat(R)
    angle = 2 * torch.atan2(torch.linalg.norm(dq[:, 1:], dim=-1), dq[:, 0])  # [N], in [0, pi]
    axis = dq[:, 1:] / torch.linalg.norm(dq[:, 1:], dim=-1, keepdim=True).clamp(min=1e-9)
    if float(angle.max()) < 1e-3:
        return line(p0, p1, q1, gripper, 0.03, tol, max_steps)
    # the centre c: (I - R) c = p1 - R p0, solved in the plane across the axis, c . axis = p0 . axis
    eye = torch.eye(3, dtype=p0.dtype).expand_as(R)
    A = torch.cat([eye - R, axis[:, None, :]], 1)  # [N, 4, 3]
    b = torch.cat([p1 - (R @ p0[..., None])[..., 0], (axis * p0).sum(-1, keepdim=True)], -1)
    c = torch.linalg.lstsq(A, b[..., None]).solution[..., 0]
    n = int(torch.ceil(angle.max() / piece).clamp(min=1))
    out = []
    for i in range(1, n + 1):
        qi = axis_angle_to_quat(axis, angle * (i / n))
        Ri = quat_to_matrix(qi)
        out.append(Waypoint(c + (Ri @ (p0 - c)[..., None])[..., 0], quat_mul(qi, q0), gripper, tol, max_steps))
    return out


def transition(previous, step, tcp_p: torch.Tensor, tcp_q: torch.Tensor, pos_next: torch.Tensor | None = None,
               quat_next: torch.Tensor | None = None, memory: dict | None = None) -> list[Waypoint]:
    """Safe moves between two steps, from the TCP pose (``tcp_p`` [N, 3], ``tcp_q`` [N, 4], the
    robot's own FK): before a new grasp the TCP turns, while it rises, to the next keypoint's
    orientation ``quat_next``, so that the arm does not sweep through what it just let go of; what
    is carried to a release keypoint ``pos_next`` is first lifted straight up to the height it
    will travel at. A step with its own ``transition`` gets that instead."""
    if previous is None:
        return []
    if getattr(step, "transition", None) is not None:  # the step's own
        return list(step.transition(previous, tcp_p.clone(), tcp_q.clone(), pos_next, quat_next, memory or {}))
    p, q = tcp_p.clone(), tcp_q.clone()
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
        b = p + BACK_OFF * back
        w = [Waypoint(b, q, OPEN, 0.02, 40)]
        # a top-down release (into a drawer's tray) rises clear before the hand moves on: level at
        # the release height the pads (19 mm below the TCP) caught the drawer's front panel and
        # dragged it 16-24 mm further open, where the push then came down on it (measured, seed 20003)
        top = torch.acos((back * up).sum(-1).clamp(-1, 1)) < SIDE_GRASP_ANGLE
        if bool(top.all()):
            b = b + (RISE - BACK_OFF) * up
            w.append(Waypoint(b, q, OPEN, 0.02, 30))
        if step.gripper == "closed":
            w.append(Waypoint(b, q, CLOSED, hold=GRIP_STEPS // 2))
        return w
    return []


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


STROKE_PIECE = 0.02  # m: a stroke goes in pieces of at most this (it stays on its line and height)


def stroke(start: torch.Tensor, end: torch.Tensor, across: torch.Tensor, offsets, quat: torch.Tensor,
           gripper: float = CLOSED, piece: float = STROKE_PIECE, tol: float = 0.006, max_steps: int = 12) -> list[Waypoint]:
    """A brush stroke in passes: the TCP from ``start`` [N, 3] to ``end`` [N, 3] at their height,
    once per offset in ``offsets`` (m along ``across`` [N, 3], a unit vector), back and forth (the
    second pass runs end to start, and so on), moving over to the next pass's line at the end of
    each; in pieces of at most ``piece`` m, holding ``quat``. The first waypoint is the first
    pass's start (the caller comes to it from above)."""
    if not len(offsets):
        raise ValueError("stroke: give at least one pass offset")
    out: list[Waypoint] = []
    for i, o in enumerate(offsets):
        a, b = start + float(o) * across, end + float(o) * across
        if i % 2:
            a, b = b, a
        if not out:
            out.append(Waypoint(a, quat, gripper, tol, 60))
        else:
            out += line(out[-1].pos, a, quat, gripper, piece, tol, max_steps)
        out += line(a, b, quat, gripper, piece, tol, max_steps)
    return out


# ------------------------------------------------------------------ a held tool's point, a scoop
def tcp_for_tool(tool_pos: torch.Tensor, tool_offset: torch.Tensor, quat: torch.Tensor) -> torch.Tensor:
    """The TCP position [N, 3] that puts a held tool's point (``tool_offset`` [N, 3], in the TCP
    frame, as measured once the grasp closed) at ``tool_pos`` [N, 3] with the hand at ``quat``."""
    return tool_pos - (quat_to_matrix(quat) @ tool_offset.to(tool_pos)[..., None])[..., 0]


def pitched(quat: torch.Tensor, heading: torch.Tensor, angle) -> torch.Tensor:
    """``quat`` [N, 4] turned ``angle`` rad (scalar or [N]) about the horizontal axis across
    ``heading`` [N, 3] (unit, horizontal): positive tips what points along ``heading`` down."""
    up = torch.zeros_like(heading)
    up[:, 2] = 1.0
    axis = torch.cross(up, heading, dim=-1)
    a = torch.as_tensor(angle, dtype=heading.dtype).expand(len(heading)).clone()
    return quat_mul(axis_angle_to_quat(axis, a), quat)


def scoop(entry: torch.Tensor, heading: torch.Tensor, level_quat: torch.Tensor, tool_offset: torch.Tensor,
          dip: float, drag: float, drop: float, level_to: float, lift: float, lift_tilt: float,
          above: float = 0.08, drag_pieces: int = 8, lift_pieces: int = 6, gripper: float = CLOSED,
          tol: float = 0.006, max_steps: int = 20) -> list[Waypoint]:
    """A scoop with a held tool (a spoon), as TCP waypoints: the tool point (``tool_offset`` [N, 3]
    in the TCP frame) over ``entry`` [N, 3] by ``above``, tipped ``dip`` rad down along
    ``heading`` [N, 3] (unit, horizontal; the hand at ``level_quat`` [N, 4] holds the tool level
    and pointing along it); down onto ``entry`` (tip-down); the drag: ``drag`` m along ``heading``
    while it sinks ``drop`` m and levels to ``level_to`` rad, in ``drag_pieces``; the lift:
    ``lift`` m straight up while it turns to ``lift_tilt`` rad (negative: tip up, so that the load
    stays), in ``lift_pieces``. Every pose a function of the entry and the measured tool point."""
    up = torch.zeros_like(entry)
    up[:, 2] = 1.0

    def at(tool, angle, tol_=tol, steps=max_steps):
        q = pitched(level_quat, heading, angle)
        return Waypoint(tcp_for_tool(tool, tool_offset, q), q, gripper, tol_, steps, rot_tol=0.08)

    w = [at(entry + above * up, dip, 0.015, 80)]
    w += [at(entry + above * up * (1 - i / 4), dip) for i in range(1, 5)]
    for i in range(1, drag_pieces + 1):
        f = i / drag_pieces
        w.append(at(entry + f * drag * heading - f * drop * up, dip + f * (level_to - dip)))
    end = entry + drag * heading - drop * up
    for i in range(1, lift_pieces + 1):
        f = i / lift_pieces
        w.append(at(end + f * lift * up, level_to + f * (lift_tilt - level_to), 0.01))
    return w

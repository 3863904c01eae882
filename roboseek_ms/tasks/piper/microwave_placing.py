"""RoboSeek-MicrowavePlacing-v1 (AgileX Piper): open the microwave's side-hinged door, grab the
onigiri inside, put it on the plate (the paper's "Microwave Placing": "open the microwave, grab an
onigiri inside and place it").

The layout is the reach search's (tests/test_microwave_placing.py, ``reach_rows``): the Piper
follows the handle along the door's arc only while the base stands about in line with the hinge
(the door's normal at the handle then turns toward the radial direction as it opens), and from
there an open door of less than about 80 degrees hides the whole cavity. So the door is pulled by
its handle to ``PULL_TARGET`` and then pushed on to ``PUSH_TARGET`` from its inner side, the hand
coming round the free edge (tasks.md, 4.6); the hinge stands ``hinge_y`` to the base's left so
that the opened door passes beside the base, not into it.
"""

from __future__ import annotations

import math

import numpy as np
import sapien
import torch
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.pose import Pose

from roboseek_ms.rewardgen.runtime import Quantity, state_reward
from roboseek_ms.tasks.assets import build_asset
from roboseek_ms.tasks.base import RoboSeekTaskEnv, TaskSpec
from roboseek_ms.tasks.motion import CLOSED, GRIP_STEPS, OPEN, RELEASE_HEIGHT, Waypoint, arc, line
from roboseek_ms.tasks.objects import DoorModel, DoorTask, surface_points
from roboseek_ms.tasks.predicates import on_disc, to_disc
from roboseek_ms.tasks.rewards import TCP_POS, distance_to_points
from roboseek_ms.tasks.scene import build_tabletop
from roboseek_ms.tasks.steps import TaskStep
from roboseek_ms.utils.geometry import axis_angle_to_quat, matrix_to_quat, quat_mul, quat_slerp, quat_to_matrix, yaw_quat

ENV_ID = "RoboSeek-MicrowavePlacing-v1"
SPEC = TaskSpec(ENV_ID, objects=("microwave", "onigiri", "plate"), robots=("piper",),
                capture={"microwave": {"qpos": {"door_joint": 1.2}, "template": "door_left"}})
HANDLE_TILT = 1.0
"""rad the handle grasp's approach is pitched down from the horizontal, about the closing axis
(level, across the vertical bar): the reach search followed the handle along the arc to 50
degrees at a pitch of 1.0, to 40 at 0.7 (tasks.md, 4.6: no level approach at all)."""
HANDLE_RAISE = 0.02  # m up the vertical bar from its middle, where the Piper reaches it along the arc
ONIGIRI_TILT = 0.5
"""rad the onigiri grasp's approach is pitched down from the horizontal (into the cavity, under
its ceiling), fingers closing level across the onigiri's width."""
GRASP_DEPTH = {"handle": 0.012, "onigiri": 0.012}
"""m the grasps' TCP goes past the keypoint along the approach: the Piper's TCP lies on its
fingertips' plane (Drawer Pick-Out: held at the very tips a bar slips out)."""
PULL_TARGET = 0.75  # rad (43 degrees): open_door pulls the handle along the arc this far
PULL_ENOUGH = 0.5  # rad: open_door has done its part past this
PUSH_TARGET = 1.62  # rad (93 degrees): push_door pushes the door's inner face this far (its stop at 1.75)
DOOR_OPEN = 1.35
"""rad (77 degrees): the door counts as open; less, and it hides the onigiri from the base's side
(the reach search)."""
NOMINAL_HINGE = (0.03, 0.29)
"""m: where the task designer's plan puts the hinge from the handle's bar: behind it (the
handle's standoff) and beside it along the closing axis, toward the hinged edge (the library
microwave's, measured once); open_door's nominal offset is the handle grasp carried about it by
``PULL_TARGET``, push_door's the push's end about it at ``PUSH_TARGET``. CEM refines them."""
DOOR_WIDTH = 0.33  # m: the plan's door width (the library's 0.31 to 0.34), to come round its free edge
DOOR_THICKNESS = 0.02  # m: the plan's door (its inner face this far behind the hinge line)
PUSH_RADIUS = 0.15  # m from the hinge where the closed fingers push the door's inner face
PUSH_Z = 0.04  # m above the handle grasp's height where the push goes (the gripper's body over the door's top)
PUSH_LEAN = 0.35  # rad the pushing hand leans from straight down, away from the robot's base
FINGER_HALF = 0.0265  # m: a closed Piper finger's thickness along the closing axis (facts' finger box)
PUSH_IN = 0.006  # m the push's end pose lies into the door's face (the fingers press it)
PUSH_LEAD = 0.3  # rad: the push starts this far behind (more shut than) the angle the pull reached
EDGE_CLEAR = (0.04, 0.07, 0.07)
"""m: round the free edge: out from the door's outer face, past its free edge, in on its inner
side. Over the door's top instead (TCP 0.29 m up) lies 7-11 cm out of the Piper's reach there."""
RELEASE_CLEARANCE = 0.05  # m above the plate's centre keypoint where the onigiri is let go
BACK_OUT = 0.13  # m the held onigiri backs out of the cavity along the grasp's approach
CARRY_Z = 0.20  # m: the TCP's height the onigiri is carried at to the plate
ON_PLATE_MARGIN = 0.03  # m inside the plate's rim
ON_PLATE_HEIGHT = 0.06  # m above the plate's centre keypoint, at most
INSIDE_MARGIN = 0.005  # m inside the cavity's boards
IDENTITY = (1.0, 0.0, 0.0, 0.0)
UP = (0.0, 0.0, 1.0)


# ---------------------------------------------------------------------------------------------- #
# the plan, in a frame where the closed door faces -x, the hinge at +y of the handle, the handle
# grasp's TCP at the origin (what the nominal offsets of the derived steps are worked in)
# ---------------------------------------------------------------------------------------------- #
def _handle_quat(tilt: float = HANDLE_TILT) -> torch.Tensor:
    """[1, 4] the handle grasp in that frame: approach +x pitched ``tilt`` down, closing along +y."""
    q0 = torch.tensor([[math.sqrt(0.5), 0.0, math.sqrt(0.5), 0.0]], dtype=torch.float64)  # FRONT_QUAT_Y
    return quat_mul(q0, axis_angle_to_quat(torch.tensor([[0.0, 1.0, 0.0]], dtype=torch.float64),
                                           torch.tensor([tilt], dtype=torch.float64)))


def _plan_hinge(tilt: float = HANDLE_TILT, hinge=NOMINAL_HINGE) -> torch.Tensor:
    d = GRASP_DEPTH["handle"]
    return torch.tensor([hinge[0] - d * math.cos(tilt), hinge[1], 0.0], dtype=torch.float64)


def _turn(angle: float) -> torch.Tensor:
    """[3, 3] the door's turn by ``angle`` rad about its hinge (about -z: the free edge toward -x)."""
    return quat_to_matrix(axis_angle_to_quat(torch.tensor([[0.0, 0.0, -1.0]], dtype=torch.float64),
                                             torch.tensor([angle], dtype=torch.float64)))[0]


def nominal_pull_offset(angle: float = PULL_TARGET, tilt: float = HANDLE_TILT, hinge=NOMINAL_HINGE) -> tuple[tuple, tuple]:
    """open_door's nominal ((x, y, z), (w, x, y, z)) in the handle grasp's TCP frame: the grasp
    carried ``angle`` about the hinge ``hinge`` (behind the bar, beside it)."""
    R0 = quat_to_matrix(_handle_quat(tilt))[0]
    c = _plan_hinge(tilt, hinge)
    R = _turn(angle)
    p1 = c - R @ c
    q = matrix_to_quat((R0.T @ R @ R0)[None])[0]
    return tuple(float(x) for x in R0.T @ p1), tuple(float(x) for x in q)


def nominal_push_offset(pull: float = PULL_TARGET, push: float = PUSH_TARGET, tilt: float = HANDLE_TILT,
                        hinge=NOMINAL_HINGE) -> tuple[tuple, tuple]:
    """push_door's nominal ((x, y, z), IDENTITY) in the pulled handle's TCP frame (open_door's
    end): the closed fingers' middle on the door's inner face ``PUSH_RADIUS`` from the hinge with
    the door at ``push``, ``PUSH_Z`` above the grasp. Only the position is the step's: the motion
    turns the hand as it goes (:func:`push_quat`)."""
    R0 = quat_to_matrix(_handle_quat(tilt))[0]
    c = _plan_hinge(tilt, hinge)
    on_face = torch.tensor([DOOR_THICKNESS + FINGER_HALF - PUSH_IN, -PUSH_RADIUS, PUSH_Z], dtype=torch.float64)
    # in the closed-door frame, the pull's end TCP frame is the grasp's turned by ``pull``
    p_end = c + _turn(push) @ on_face
    R1 = _turn(pull) @ R0
    p1 = c - _turn(pull) @ c
    return tuple(float(x) for x in R1.T @ (p_end - p1)), IDENTITY


# ---------------------------------------------------------------------------------------------- #
# motions: functions of the robot's own records (its TCP where each step ended) and the keypoint
# ---------------------------------------------------------------------------------------------- #
def _up(like: torch.Tensor) -> torch.Tensor:
    u = torch.zeros_like(like)
    u[..., 2] = 1.0
    return u


def _level(v: torch.Tensor) -> torch.Tensor:
    v = v.clone()
    v[..., 2] = 0.0
    return v / torch.linalg.norm(v, dim=-1, keepdim=True).clamp(min=1e-9)


def radial_lean(pos: torch.Tensor, lean: float) -> torch.Tensor:
    """Orientations [N, 4] at ``pos`` [N, 3]: the approach leaning ``lean`` rad from straight down
    away from the robot's base (the world's origin), the fingers closing level across that."""
    d = _level(pos)
    up = _up(pos)
    y = torch.cross(up, d, dim=-1)
    z = math.sin(lean) * d - math.cos(lean) * up
    return matrix_to_quat(torch.stack([torch.cross(y, z, dim=-1), y, z], -1))


def push_quat(pos: torch.Tensor) -> torch.Tensor:
    return radial_lean(pos, PUSH_LEAN)


def heading_turn(q0: torch.Tensor, q1: torch.Tensor) -> torch.Tensor:
    """[N] the signed turn (rad, about +z) from the heading of ``q0``'s approach axis to ``q1``'s."""
    a0, a1 = _level(quat_to_matrix(q0)[:, :, 2]), _level(quat_to_matrix(q1)[:, :, 2])
    return torch.atan2(a0[:, 0] * a1[:, 1] - a0[:, 1] * a1[:, 0], (a0 * a1).sum(-1))


def pull_quat(pos: torch.Tensor, quat: torch.Tensor, frame_pos: torch.Tensor, frame_quat: torch.Tensor,
              tilt: float = HANDLE_TILT, hinge=NOMINAL_HINGE) -> torch.Tensor:
    """open_door's orientation [N, 4] at its keypoint ``pos``: ``quat`` (the grasp frame's turned
    by the nominal offset's turn) turned further about the vertical by as much as ``pos`` lies
    further along the arc about the plan's hinge (behind and beside the handle grasp's frame
    ``frame_pos``, ``frame_quat``) than that turn. At the nominal offset it is ``quat`` itself; a
    keypoint CEM moved along the arc brings its own turn, so the hand stays square to the handle
    and the pull's end pose tells the hinge right (:func:`door_from_records` reads the turn off the
    two orientations and the hinge off the two positions: measured, a pull refined 6 cm along the
    arc with the nominal turn put the push off the door in 10 of 10 trials, against 4 of 10 pushes
    missing with the nominal pull)."""
    R0 = quat_to_matrix(_handle_quat(tilt))[0].to(pos)
    fp, fq = frame_pos.to(pos), frame_quat.to(pos)
    h = fp + (quat_to_matrix(fq) @ (R0.T @ _plan_hinge(tilt, hinge).to(pos)))
    v0, v1 = (fp - h)[:, :2], (pos - h)[:, :2]
    along = torch.atan2(v0[:, 0] * v1[:, 1] - v0[:, 1] * v1[:, 0], (v0 * v1).sum(-1))
    extra = along - heading_turn(fq, quat)
    extra = torch.atan2(torch.sin(extra), torch.cos(extra))
    return quat_mul(yaw_quat(extra.to(quat)), quat)


def door_from_records(memory: dict, pos: torch.Tensor) -> dict[str, torch.Tensor]:
    """The door as the robot's own records tell it (the TCP where the handle grasp and the pull
    ended; what the hand held turned with it): the hinge's centre (the arc's, [N, 3]), the turn
    the pull made about the vertical (signed, [N]), at the pull's end the door's inner normal
    (the grasp's approach, level) and its line from the hinge to the free edge ([N, 3] each).
    Without the records, the plan's hinge from the keypoint ``pos``' frame is not known: the
    nominal hinge beside ``pos``."""
    g, e = memory.get("grasp_handle"), memory.get("open_door")
    if g is None or e is None:
        raise ValueError("push_door needs the records of grasp_handle and open_door (the hinge comes from them)")
    g_p, g_q = g.tcp_pos.to(pos), g.tcp_quat.to(pos)
    e_p, e_q = e.tcp_pos.to(pos), e.tcp_quat.to(pos)
    turn = heading_turn(g_q, e_q)  # the turn about the vertical between the two grasp orientations
    # the centre: the point whose turn by ``turn`` carries g_p to e_p (in the plane)
    d = (e_p - g_p)[:, :2]
    mid = (e_p + g_p)[:, :2] / 2
    perp = torch.stack([-d[:, 1], d[:, 0]], -1)
    tan = torch.tan((turn / 2).clamp(min=-1.5, max=1.5))
    safe = torch.where(tan.abs() > 1e-3, tan, torch.ones_like(tan))
    k = torch.where(tan.abs() > 1e-3, 0.5 / safe, torch.zeros_like(tan))  # no turn: the hinge unknown, at mid
    c = torch.cat([mid + k[:, None] * perp, e_p[:, 2:]], -1)
    n_in = _level(quat_to_matrix(e_q)[:, :, 2])  # the door's inner normal: the pull's approach, level
    t = torch.cross(n_in, _up(n_in), dim=-1)  # level, across the approach
    t = torch.where(((e_p - c) * t).sum(-1, keepdim=True) < 0, -t, t)  # from the hinge toward the free edge
    return {"hinge": c, "turn": turn, "n_in": n_in, "along": t, "grasp_pos": g_p, "pull_pos": e_p, "pull_quat": e_q}


def _rotate_about(p: torch.Tensor, c: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """``p`` [N, 3] turned by ``angle`` [N] rad about the vertical through ``c`` [N, 3]."""
    ca, sa = torch.cos(angle), torch.sin(angle)
    v = p - c
    return c + torch.stack([ca * v[:, 0] - sa * v[:, 1], sa * v[:, 0] + ca * v[:, 1], v[:, 2]], -1)


def edge_points(door: dict) -> list[tuple[str, torch.Tensor]]:
    """From the let-go handle round the door's free edge to its inner side, ``PUSH_Z`` up: back
    off out of the door's face, past the free edge, in on its inner side (``EDGE_CLEAR``)."""
    c, n, t, e = door["hinge"], door["n_in"], door["along"], door["pull_pos"]
    out, past, inner = EDGE_CLEAR
    r = DOOR_WIDTH + past
    z = _up(e) * PUSH_Z
    base = c.clone()
    base[:, 2] = e[:, 2]
    return [("back off", e - out * n), ("out", e - out * n + z),
            ("past the edge", base + r * t - out * n + z), ("inner side", base + r * t + (DOOR_THICKNESS + inner) * n + z)]


def edge_transition(previous, tcp_p, tcp_q, pos, quat, memory) -> list[Waypoint]:
    """push_door's transition from the pulled handle: let go, back off, close the fingers (open,
    they span 13 cm along the door's line round its edge: they knocked the door 0.1 rad back shut
    in 3 of 20 seeds, measured), up, then round the free edge (:func:`edge_points`), turning to
    the push's lean on the way past it."""
    door = door_from_records(memory, pos.to(tcp_p))
    (_, pb), (_, po), (_, pp), (_, pi) = edge_points(door)
    w = [Waypoint(tcp_p, tcp_q, OPEN, hold=GRIP_STEPS // 2 + 2), Waypoint(pb, tcp_q, OPEN, 0.01, 25),
         Waypoint(pb, tcp_q, CLOSED, hold=GRIP_STEPS)]
    w += [Waypoint(po, tcp_q, CLOSED, 0.015, 30)]
    w += [Waypoint(po + (pp - po) * (i / 3), quat_slerp(tcp_q, push_quat(pp), i / 3), CLOSED, 0.015, 30) for i in range(1, 4)]
    w += [Waypoint(pp + (pi - pp) * (i / 2), push_quat(pp + (pi - pp) * (i / 2)), CLOSED, 0.012, 30) for i in range(1, 3)]
    return w


def push_points(pos: torch.Tensor, memory: dict) -> list[tuple[str, torch.Tensor]]:
    """push_door's positions for its keypoint ``pos`` (the push's end): in along the door's inner
    side to ``PUSH_RADIUS`` from the hinge, ``PUSH_LEAD`` more shut than the pull reached, then
    along the arc about the hinge to the keypoint, in pieces of about 10 degrees."""
    door = door_from_records(memory, pos)
    c, n, t = door["hinge"], door["n_in"], door["along"]
    base = c.clone()
    base[:, 2] = pos[:, 2]
    at_pull = base + PUSH_RADIUS * t + (DOOR_THICKNESS + FINGER_HALF + 0.015) * n
    sense = torch.sign(door["turn"]).where(door["turn"].abs() > 1e-3, -torch.ones_like(door["turn"]))
    start = _rotate_about(at_pull, base, -sense * PUSH_LEAD)
    # along the inner side to the start, from the edge
    _, inner = edge_points(door)[-1]
    pts = [(f"in {i}", inner + (start - inner) * (i / 3)) for i in range(1, 4)]
    # the arc from the start to the keypoint about the hinge
    v0, v1 = (start - base)[:, :2], (pos - base)[:, :2]
    sweep = torch.atan2(v0[:, 0] * v1[:, 1] - v0[:, 1] * v1[:, 0], (v0 * v1).sum(-1))
    r0, r1 = torch.linalg.norm(v0, dim=-1), torch.linalg.norm(v1, dim=-1)
    n_arc = int(torch.ceil(sweep.abs().max() / 0.17).clamp(min=1))
    for i in range(1, n_arc + 1):
        f = i / n_arc
        p = _rotate_about(start, base, sweep * f)
        v = p - base
        v[:, :2] *= ((r0 + (r1 - r0) * f) / r0.clamp(min=1e-6))[:, None]
        v[:, 2] = start[:, 2] - base[:, 2] + (pos[:, 2] - start[:, 2]) * f
        pts.append((f"arc {i}", base + v))
    return pts


def push_motion(pos: torch.Tensor, quat: torch.Tensor, memory: dict) -> list[Waypoint]:
    """push_door's waypoints (:func:`push_points`), fingers closed, then a moment at the end and
    a few cm back off the door's face (toward the cavity: the door stays where it was pushed)."""
    pts = push_points(pos, memory)
    w = [Waypoint(p, push_quat(p), CLOSED, 0.01, 30) for _, p in pts]
    end = pts[-1][1]
    w += [Waypoint(end, push_quat(end), CLOSED, hold=4)]
    door = door_from_records(memory, pos)
    back = _rotate_about(end, door["hinge"], -torch.sign(door["turn"]).where(door["turn"].abs() > 1e-3, -torch.ones_like(door["turn"])) * 0.25)
    return w + [Waypoint(back, push_quat(back), CLOSED, 0.015, 25)]


def onigiri_transition(previous, tcp_p, tcp_q, pos, quat, memory) -> list[Waypoint]:
    """grasp_onigiri's transition from the pushed door: up over the push's height, then over to
    the grasp's back-off point, level, turning on the way (the default backs off along the
    steep push's approach, up and toward the base, then rises: the same, ending higher)."""
    a = quat_to_matrix(quat)[:, :, 2]
    start = pos + GRASP_DEPTH["onigiri"] * a - 0.08 * a
    top = tcp_p.clone()
    top[:, 2] = torch.maximum(tcp_p[:, 2] + 0.03, start[:, 2] + 0.03)
    w = [Waypoint(tcp_p, tcp_q, OPEN, hold=GRIP_STEPS // 2), Waypoint(top, tcp_q, OPEN, 0.015, 25)]
    over = start.clone()
    over[:, 2] = top[:, 2]
    w += [Waypoint(top + (over - top) * (i / 4), quat_slerp(tcp_q, quat, i / 4), OPEN, 0.02, 30) for i in range(1, 5)]
    return w


def onigiri_grasp_motion(pos: torch.Tensor, quat: torch.Tensor, memory: dict) -> list[Waypoint]:
    """grasp_onigiri's waypoints: the back-off point 8 cm out along the approach, in along it in
    pieces to ``GRASP_DEPTH`` past the keypoint, close."""
    a = quat_to_matrix(quat)[:, :, 2]
    g = pos + GRASP_DEPTH["onigiri"] * a
    b = g - 0.08 * a
    return [Waypoint(b, quat, OPEN, 0.012, 60), *line(b, g, quat, OPEN, 0.02, tol=0.008, max_steps=20)[:-1],
            Waypoint(g, quat, OPEN, 0.006, 40), Waypoint(g, quat, CLOSED, hold=GRIP_STEPS, grasp=True)]


def carry_points(tcp_p: torch.Tensor, tcp_q: torch.Tensor) -> list[tuple[str, torch.Tensor]]:
    """place_onigiri's way out: back out of the cavity along the grasp's approach by ``BACK_OUT``
    (in pieces, under the cavity's ceiling), then up to ``CARRY_Z``."""
    a = quat_to_matrix(tcp_q)[:, :, 2]
    out = tcp_p - BACK_OUT * a
    pts = [(f"out {i}", tcp_p + (out - tcp_p) * (i / 3)) for i in range(1, 4)]
    top = out.clone()
    top[:, 2] = torch.clamp(top[:, 2], min=CARRY_Z)
    return pts + [("up", top)]


def carry_transition(previous, tcp_p, tcp_q, pos, quat, memory) -> list[Waypoint]:
    return [Waypoint(p, tcp_q, CLOSED, 0.015, 25) for _, p in carry_points(tcp_p, tcp_q)]


def release_points(pos: torch.Tensor, quat: torch.Tensor, memory: dict) -> list[tuple[str, torch.Tensor, torch.Tensor]]:
    """place_onigiri's poses: over the plate's centre keypoint ``pos`` at ``RELEASE_HEIGHT``, then
    ``RELEASE_CLEARANCE`` above it; the grasp's orientation turned about the vertical toward the
    plate (the onigiri held as it was taken)."""
    q = quat
    if "grasp_onigiri" in memory:
        g = memory["grasp_onigiri"]
        q_g, p_g = g.tcp_quat.to(pos), g.tcp_pos.to(pos)
        turn = torch.atan2(pos[:, 1], pos[:, 0]) - torch.atan2(p_g[:, 1], p_g[:, 0])
        q = quat_mul(yaw_quat(turn), q_g)
    at = pos + RELEASE_CLEARANCE * _up(pos)
    return [("over the plate", at + RELEASE_HEIGHT * _up(pos), q), ("release", at, q)]


def release_motion(pos: torch.Tensor, quat: torch.Tensor, memory: dict) -> list[Waypoint]:
    (_, po, qo), (_, pa, qa) = release_points(pos, quat, memory)
    return [Waypoint(po, qo, CLOSED, 0.02, 60), Waypoint(pa, qa, CLOSED, 0.01, 40),
            Waypoint(pa, qa, OPEN, hold=GRIP_STEPS), Waypoint(pa + 0.06 * _up(pa), qa, OPEN, 0.02, 25)]


def door_arc_motion(pos: torch.Tensor, quat: torch.Tensor, memory: dict) -> list[Waypoint]:
    """open_door's waypoints: from where the handle grasp ended along the arc that carries that
    pose to the keypoint (the door about its hinge), in pieces, fingers closed."""
    if "grasp_handle" not in memory:
        return [Waypoint(pos, quat, CLOSED, 0.01, 60), Waypoint(pos, quat, CLOSED, hold=6)]
    g = memory["grasp_handle"]
    quat = pull_quat(pos, quat, *g.frame())
    w = arc(g.tcp_pos.to(pos), g.tcp_quat.to(pos), pos, quat, CLOSED, tol=0.01, max_steps=25)
    return [*w[:-1], Waypoint(pos, quat, CLOSED, 0.008, 50), Waypoint(pos, quat, CLOSED, hold=4)]


# ---------------------------------------------------------------------------------------------- #
def _part(e, which: str):
    return e.door_link if which == "door" else e.onigiri


PARTS = ("door", "onigiri")
REWARD_STATE = (
    Quantity("door_angle", "[N]", "rad", "how far the microwave's door is turned open about its hinge (0: shut)",
             read=lambda e, _: e.door_angle),
    Quantity("grasped", "[N]", "bool", "the gripper holds the part (the door, or the onigiri)", PARTS,
             read=lambda e, a: e.grasped(_part(e, a))),
    Quantity("tcp_to_surface", "[N]", "m", "from the TCP (between the fingertips) to the nearest point of the "
             "part's surface", PARTS, read=lambda e, a: e.tcp_to_surface(a)),
    Quantity("onigiri_in_microwave", "[N]", "bool", "the onigiri's centre inside the microwave's cavity",
             read=lambda e, _: e.onigiri_in_microwave),
    Quantity("onigiri_on_plate", "[N]", "bool", "the onigiri's centre over the plate (inside its rim) and resting "
             "low on it", read=lambda e, _: e.onigiri_on_plate),
    Quantity("onigiri_to_plate", "[N]", "m", "from the onigiri's centre to the plate's disc, horizontally (0 over "
             "it)", read=lambda e, _: e.onigiri_to_plate()),
    TCP_POS,
    Quantity("part_pos", "[N, 3]", "m", "the part's origin in the world frame", PARTS,
             read=lambda e, a: _part(e, a).pose.p),
)
"""What a reward of Microwave Placing may read (:mod:`roboseek_ms.rewardgen.runtime`)."""


@state_reward(REWARD_STATE)
def reward_grasp_handle(s):
    """Held, plus an exponential kernel of the fingers' distance to the door."""
    return s.grasped("door").float() + 0.5 * torch.exp(-s.tcp_to_surface("door") / 0.03)


@state_reward(REWARD_STATE)
def reward_open_door(s):
    """The door's angle (rad)."""
    return s.door_angle


@state_reward(REWARD_STATE)
def reward_push_door(s):
    """The door's angle (rad)."""
    return s.door_angle


@state_reward(REWARD_STATE)
def reward_grasp_onigiri(s):
    """Held, plus an exponential kernel of the fingers' distance to the onigiri."""
    return s.grasped("onigiri").float() + 0.5 * torch.exp(-s.tcp_to_surface("onigiri") / 0.03)


@state_reward(REWARD_STATE)
def reward_place_onigiri(s):
    """On the plate and let go, less the onigiri's distance to the plate."""
    return (s.onigiri_on_plate & ~s.grasped("onigiri")).float() - s.onigiri_to_plate


@register_env(ENV_ID, max_episode_steps=1400)
class MicrowavePlacingEnv(DoorTask, RoboSeekTaskEnv):
    """
    **Task description:** the AgileX Piper opens the microwave's side-hinged door (pulled by its
    vertical handle along the door's arc, then pushed on from its inner side), grabs the onigiri
    standing inside and puts it on the plate beside the microwave.

    **Steps** (``task_steps``, in order): ``grasp_handle`` (perceived: the handle, the approach
    pitched ``HANDLE_TILT`` down, fingers closing level across the vertical bar), ``open_door``
    (derived: the grasp carried ``PULL_TARGET`` along the door's arc, in the handle grasp's
    frame), ``push_door`` (derived: the push's end on the door's inner face at ``PUSH_TARGET``, in
    the pulled handle's frame; the hand lets go, comes round the free edge to its inner side and
    pushes along the arc about the hinge it found from its own two records), ``grasp_onigiri`` (perceived: the
    onigiri, from its face, pitched ``ONIGIRI_TILT`` down, fingers closing across its width),
    ``place_onigiri`` (perceived: the plate's centre; backed out of the cavity first, let go
    ``RELEASE_CLEARANCE`` above it).

    **Randomizations:** the microwave's x/y/yaw (its front face ``front_x`` in front of the base,
    its hinge ``hinge_y`` to the left), the onigiri's place and yaw on the cavity's floor (near the
    front, on the free edge's side, facing the base), the plate's x/y on the table in front of
    the control panel, the robot's rest pose plus small joint noise. Proxy-real also draws the
    objects' and the robot's physics per episode (the door's damping and friction, the onigiri's
    mass, friction).

    **Success conditions:** the onigiri on the plate (its centre within the plate's radius less
    3 cm, at most 6 cm above the plate's centre keypoint), out of the cavity, released. The door's
    state is not judged at the end.

    **Observations:** agent state, ``tcp_pose``, ``step_index`` and the ground-truth
    ``door_angle``, ``onigiri_pose``, ``handle_pose``, ``plate_pose`` (for training and tests; a
    method in proxy-real sees none of them).
    """

    DOOR_ASSET = "microwave"

    SPEC = SPEC
    REWARD_STATE = REWARD_STATE
    SUPPORTED_ROBOTS = list(SPEC.robots)
    TASK_CAMERA = ([0.05, -0.6, 0.65], [0.4, -0.12, 0.08])
    RENDER_CAMERA = ([0.0, -1.0, 0.8], [0.4, -0.1, 0.1])
    KEYPOINT_ALIASES = {"microwave": {"handle": ("handle", "moving_front")}, "onigiri": {"grasp": ("grasp", "top")},
                        "plate": {"center": ("center", "top")}}
    DERIVED_KEYPOINTS = {"microwave": ("handle_open", "push_end"), "onigiri": (), "plate": ()}

    def __init__(self, *args, robot_uids: str = "piper", front_x: float = 0.40, hinge_y: float = 0.07,
                 placement_jitter: tuple = (0.015, 0.02, 0.05), **kwargs):
        self.placement_jitter = tuple(map(float, placement_jitter))
        self.front_x = float(front_x)
        self.hinge_y = float(hinge_y)
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    def _make_steps(self) -> tuple[TaskStep, ...]:
        self.door_model = DoorModel(self.packages["microwave"])
        return (
            TaskStep("grasp_handle", "microwave", "handle", "open_then_close", orient="front_across", tilt=HANDLE_TILT,
                     reward=reward_grasp_handle, success=lambda e: e.handle_grasped(), budget=170,
                     doc="the fingers closed on the door's vertical handle bar, holding the door"),
            TaskStep("open_door", "microwave", "handle_open", "closed", frame="grasp_handle",
                     offset=nominal_pull_offset(), reward=reward_open_door,
                     success=lambda e: e.door_angle >= PULL_ENOUGH, budget=120, motion=door_arc_motion,
                     doc=f"the door pulled open past {PULL_ENOUGH} rad along its arc by the handle"),
            TaskStep("push_door", "microwave", "push_end", "closed", frame="open_door",
                     offset=nominal_push_offset(), reward=reward_push_door,
                     success=lambda e: e.door_angle >= DOOR_OPEN, budget=260, motion=push_motion,
                     transition=edge_transition,
                     doc=f"the door pushed open past {DOOR_OPEN} rad from its inner side"),
            TaskStep("grasp_onigiri", "onigiri", "grasp", "open_then_close", orient="front_across", tilt=ONIGIRI_TILT,
                     reward=reward_grasp_onigiri, success=lambda e: e.grasped(e.onigiri), budget=200,
                     motion=onigiri_grasp_motion, transition=onigiri_transition,
                     doc="the onigiri held in the gripper"),
            TaskStep("place_onigiri", "plate", "center", "release", reward=reward_place_onigiri,
                     success=lambda e: e.onigiri_on_plate & ~e.onigiri_in_microwave & ~e.grasped(e.onigiri),
                     budget=200, motion=release_motion, transition=carry_transition,
                     doc="the onigiri let go on the plate, out of the microwave"),
        )

    # ------------------------------------------------------------------ scene
    def _load_task_scene(self, options: dict):
        build_tabletop(self.scene)
        dirs = self.package_dirs
        self.microwave = build_asset(self.scene, dirs["microwave"], name="microwave", initial_pose=sapien.Pose([0.6, -0.15, 0.0]))
        self.onigiri = build_asset(self.scene, dirs["onigiri"], name="onigiri", initial_pose=sapien.Pose([0.5, -0.15, 0.03]))
        self.plate = build_asset(self.scene, dirs["plate"], name="plate", initial_pose=sapien.Pose([0.2, -0.35, 0.0]))
        self.objects = {"microwave": self.microwave, "onigiri": self.onigiri, "plate": self.plate}
        dm = self.door_model
        self.door_link = self.microwave.links_map[dm.link_name]
        self._door_qidx = self.microwave.active_joints_map[dm.joint_name].active_index[0]
        self._surface = {"door": torch.as_tensor(surface_points(self.packages["microwave"], dm.link_name), device=self.device),
                         "onigiri": torch.as_tensor(surface_points(self.packages["onigiri"]), device=self.device)}
        self.microwave_size = self._size()
        self._cavity = self._cavity_box()
        plate_pts = surface_points(self.packages["plate"])
        self.plate_radius = float(np.linalg.norm(plate_pts[:, :2], axis=-1).max())
        oni = surface_points(self.packages["onigiri"])
        self._onigiri_centre = torch.as_tensor((oni.min(0) + oni.max(0)) / 2, dtype=torch.float32, device=self.device)

    def _size(self) -> tuple[float, float, float]:
        pkg = self.packages["microwave"]
        if "size" in pkg:
            return tuple(float(x) for x in pkg["size"])
        pts = surface_points(pkg, self.door_model.parent_name)
        lo, hi = pts.min(0), pts.max(0)
        return float(hi[0] - lo[0]), float(hi[1] - lo[1]), float(hi[2])

    def _cavity_box(self):
        """(lo, hi) of the cavity in the carcass frame: from the front face to the back board,
        from the side board at the hinge to the hinge's far side less the door's width (the
        divider), floor to ceiling, less a margin (the library microwave: 1 cm boards and feet)."""
        D, W, H = self.microwave_size
        dm = self.door_model
        door_pts = surface_points(self.packages["microwave"], dm.link_name)
        width = float(np.ptp(door_pts[:, 1]))
        t, foot, m = 0.01, 0.01, INSIDE_MARGIN
        hinge_y = float(dm.origin[1])
        lo = torch.tensor([-D / 2 + m, hinge_y - width + m, foot + t], dtype=torch.float32, device=self.device)
        hi = torch.tensor([D / 2 - t - m, W / 2 - t - m, H - t - m], dtype=torch.float32, device=self.device)
        return lo, hi

    def _place(self, env_idx: torch.Tensor, rng) -> None:
        b = len(env_idx)
        jx, jy, jyaw = self.placement_jitter
        D, W, H = self.microwave_size
        dm = self.door_model
        f32 = dict(dtype=torch.float32)
        yaw = np.asarray(rng.uniform(-jyaw, jyaw)).reshape(b)
        mw = np.stack([self.front_x + D / 2 + rng.uniform(-jx, jx), self.hinge_y - float(dm.origin[1]) + rng.uniform(-jy, jy),
                       np.zeros(b)], -1)
        mw_pose = Pose.create_from_pq(p=torch.as_tensor(mw, **f32), q=yaw_quat(torch.as_tensor(yaw, **f32)))
        self.microwave.set_pose(mw_pose)
        self.microwave.set_qpos(torch.zeros(b, self.microwave.max_dof))
        self.microwave.set_qvel(torch.zeros(b, self.microwave.max_dof))
        # the onigiri standing on the cavity's floor near the front on the free edge's side (the
        # door opened past DOOR_OPEN leaves it in the base's sight), its face toward the base
        lo, hi = (x.cpu().numpy() for x in self._cavity)
        local = np.stack([lo[0] + 0.06 + rng.uniform(-0.01, 0.01), lo[1] + 0.085 + rng.uniform(-0.01, 0.01),
                          np.full(b, lo[2] + 0.001)], -1)
        oni_yaw = np.asarray(-0.35 + rng.uniform(-0.1, 0.1)).reshape(b)
        oni_pose = mw_pose * Pose.create_from_pq(p=torch.as_tensor(local, **f32), q=yaw_quat(torch.as_tensor(oni_yaw, **f32)))
        self.onigiri.set_pose(oni_pose)
        self.onigiri.set_linear_velocity(torch.zeros(b, 3))
        self.onigiri.set_angular_velocity(torch.zeros(b, 3))
        plate = np.stack([0.20 + rng.uniform(-0.02, 0.02), -0.35 + rng.uniform(-0.02, 0.02), np.zeros(b)], -1)
        plate_yaw = np.asarray(rng.uniform(-np.pi, np.pi)).reshape(b)
        self.plate.set_pose(Pose.create_from_pq(p=torch.as_tensor(plate, **f32), q=yaw_quat(torch.as_tensor(plate_yaw, **f32))))
        self.plate.set_linear_velocity(torch.zeros(b, 3))
        self.plate.set_angular_velocity(torch.zeros(b, 3))
        self.placements = {"microwave_pos": mw, "microwave_yaw": yaw, "onigiri_in_microwave": local,
                           "onigiri_yaw": oni_yaw, "plate_pos": plate}

    # ------------------------------------------------------------------ keypoints
    @classmethod
    def package_keypoints(cls, obj: str, pkg: dict) -> dict:
        """The handle and the onigiri's grasp with the Piper's orientations: pitched down
        (``HANDLE_TILT``, ``ONIGIRI_TILT``) about the closing axis (the TCP's y, level), the TCP
        ``GRASP_DEPTH`` past the keypoint; the handle ``HANDLE_RAISE`` up its bar. A class rule on
        the package's geometry, so that a method registering its reconstruction reads the handle
        where the sim world's ground truth has it (measured with the exact geometry: the
        package's own ``handle`` lay 7 mm short in x and 10 mm low)."""
        if obj == "microwave":
            kps = dict(DoorModel(pkg).keypoints)
            for name in ("handle", "moving_front"):
                if name in kps:
                    link, p, q = kps[name]
                    if "orientation" not in pkg["keypoints"][name]:  # a reconstruction
                        q = np.array([math.sqrt(0.5), 0.0, math.sqrt(0.5), 0.0])
                    q = _turn_about_y(q, HANDLE_TILT)
                    kps[name] = (link, p + np.array([0.0, 0.0, HANDLE_RAISE]) + GRASP_DEPTH["handle"] * _approach(q), q)
            return kps
        if obj == "onigiri":
            kp = pkg["keypoints"].get("grasp")
            if kp is None:
                return {}
            q = _turn_about_y(np.asarray(kp.get("orientation") or (math.sqrt(0.5), 0.0, math.sqrt(0.5), 0.0), float),
                              ONIGIRI_TILT)
            return {"grasp": (kp["link"], np.asarray(kp["position"], float), q)}
        return {}

    def derived_keypoint(self, obj: str, name: str):
        """``handle_open``: the handle grasp where it is with the door at ``PULL_TARGET``;
        ``push_end``: the push's end at ``PUSH_TARGET`` (ground truth, about the door's hinge)."""
        dm = self.door_model
        cab = self.microwave.pose
        axis = quat_to_matrix(cab.q) @ torch.as_tensor(dm.axis, dtype=torch.float32, device=self.device)
        hinge = (cab * Pose.create_from_pq(p=torch.as_tensor(dm.origin, dtype=torch.float32, device=self.device)[None])).p
        if name == "handle_open":
            p, q = self.keypoint_pose(obj, "handle")
            turn = axis_angle_to_quat(axis, (PULL_TARGET - self.door_angle))
            R = quat_to_matrix(turn)
            return hinge + (R @ (p - hinge)[..., None])[..., 0], quat_mul(turn, q)
        if name == "push_end":
            hp, _ = self.keypoint_pose(obj, "handle")
            local = torch.tensor([DOOR_THICKNESS + FINGER_HALF - PUSH_IN, -PUSH_RADIUS, 0.0], device=self.device)
            local = local.expand(self.num_envs, 3).clone()
            local[:, 2] = (hp[:, 2] - hinge[:, 2]) + PUSH_Z
            turn = axis_angle_to_quat(axis, torch.full((self.num_envs,), PUSH_TARGET, device=self.device))
            p = hinge + (quat_to_matrix(quat_mul(turn, cab.q)) @ local[..., None])[..., 0]
            return p, push_quat(p)
        raise KeyError(f"{ENV_ID}: no derived keypoint {name!r} of {obj!r}; valid: {self.DERIVED_KEYPOINTS[obj]}")

    # ------------------------------------------------------------------ state
    def tcp_to_surface(self, which: str) -> torch.Tensor:
        entity = _part(self, which)
        return self._memoised(("surface", which), lambda: distance_to_points(
            self.agent.tcp_pose.p, entity.pose.to_transformation_matrix(), self._surface[which]))

    def handle_grasped(self) -> torch.Tensor:
        """The judge's grasp_handle: the door held, the TCP within 2 cm of the handle keypoint's
        vertical line (along the bar)."""
        p, _ = self.keypoint_pose("microwave", "handle")
        d = self.agent.tcp_pose.p - p
        return (torch.linalg.norm(d[:, :2], dim=-1) <= 0.02) & self.grasped(self.door_link)

    def _onigiri_world(self) -> torch.Tensor:
        def f():
            c = self._onigiri_centre.expand(self.num_envs, 3)
            return (self.onigiri.pose * Pose.create_from_pq(p=c)).p

        return self._memoised("onigiri_centre", f).clone()

    @property
    def onigiri_in_microwave(self) -> torch.Tensor:
        """[N] bool: the onigiri's centre inside the cavity box."""
        p = (self.microwave.pose.inv() * Pose.create_from_pq(p=self._onigiri_world())).p
        lo, hi = self._cavity
        return ((p >= lo) & (p <= hi)).all(-1)

    @property
    def onigiri_on_plate(self) -> torch.Tensor:
        return on_disc(self._onigiri_world(), self.keypoint_pose("plate", "center")[0], self.plate_radius, ON_PLATE_MARGIN,
                       ON_PLATE_HEIGHT)

    def onigiri_to_plate(self) -> torch.Tensor:
        """[N] m from the onigiri's centre to the plate's disc (less the margin), horizontally."""
        return to_disc(self._onigiri_world(), self.keypoint_pose("plate", "center")[0], self.plate_radius, ON_PLATE_MARGIN)

    # ------------------------------------------------------------------ task
    def _evaluate_task(self) -> dict[str, torch.Tensor]:
        inside = self.onigiri_in_microwave
        on_plate = self.onigiri_on_plate
        success = on_plate & ~inside & ~self.grasped(self.onigiri)
        return {"success": success, "door_angle": self.door_angle, "door_open": self.door_angle >= DOOR_OPEN,
                "onigiri_in_microwave": inside, "onigiri_on_plate": on_plate}

    def _task_obs(self) -> dict[str, torch.Tensor]:
        hp, hq = self.keypoint_pose("microwave", "handle")
        return dict(door_angle=self.door_angle[:, None], onigiri_pose=self.onigiri.pose.raw_pose,
                    handle_pose=torch.cat([hp, hq], -1), plate_pose=self.plate.pose.raw_pose)


def _turn_about_y(q: np.ndarray, angle: float) -> np.ndarray:
    """wxyz ``q`` turned by ``angle`` about its own y (the closing axis): a front approach pitched down."""
    t = axis_angle_to_quat(torch.tensor([[0.0, 1.0, 0.0]], dtype=torch.float64), torch.tensor([angle], dtype=torch.float64))
    return quat_mul(torch.as_tensor(np.asarray(q, float))[None], t)[0].numpy()


def _approach(q: np.ndarray) -> np.ndarray:
    return quat_to_matrix(torch.as_tensor(np.asarray(q, float))[None])[0, :, 2].numpy()

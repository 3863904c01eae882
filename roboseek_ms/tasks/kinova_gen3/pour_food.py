"""RoboSeek-PourFood-v1 (Kinova Gen3): lift the pan's lid off and set it aside, grasp the pan by
its handle, pour the food out onto the plate (the paper's "Pour Food": "lift the lid of the pan and
pour the food out"; tasks.md, 4.4).

The food is a :class:`~roboseek_ms.tasks.granular.GranularFill` of 25 pieces of 6.7 mm radius
(1.2 g), laid out in the pan each episode under its lid. The pour is a tool step, as Pour Milk's:
the held pan's lip (its far rim, across the pan along the handle; measured in the TCP frame once
the grasp closed) is brought over the plate, and the hand tips the pan forward, its far side
down, in pieces, holds, and tips it back (:func:`pour_motion`). The pan turns 25-30 degrees in
the fingers once lifted (the simulated 2F-85 squeezes its handle with about 17 N): the pour is
planned to tolerate it (a high carry, a tip about the TCP; docs/tasks.md, Pour Food).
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
from roboseek_ms.tasks.granular import GranularFill, GranularSpec
from roboseek_ms.tasks.motion import CLOSED, Waypoint, line
from roboseek_ms.tasks.objects import surface_points
from roboseek_ms.tasks.predicates import fraction, points_in_cylinder, spilled, tilt, upright
from roboseek_ms.tasks.rewards import TCP_POS, distance_to_points
from roboseek_ms.tasks.steps import TaskStep
from roboseek_ms.tasks.scene import build_tabletop
from roboseek_ms.utils.geometry import axis_angle_to_quat, quat_mul, quat_to_matrix, yaw_quat

ENV_ID = "RoboSeek-PourFood-v1"
FOOD = GranularSpec("food", count=25, radius=0.0067, mass=1.2e-3, friction=(0.8, 0.6), angular_damping=2.0,
                    rgba=(0.85, 0.35, 0.2, 1.0))
"""25 diced pieces, 13.4 mm across, 1.2 g, the library ``food``'s size and friction (tasks.md, 4.4);
spheres, not its 80-face hulls (hulls jam: tasks.md, 3.3)."""
SPEC = TaskSpec(ENV_ID, objects=("pan", "pan_lid", "plate"), robots=("kinova_gen3",), fills=("food",))
PAN_AT, PLATE_AT = (0.55, 0.05), (0.45, -0.25)
"""m, the placements' centres (tasks.md, 4.4). The pan's handle points at the robot (yaw about 0:
the library pan's handle runs toward its frame's -x; tasks.md's "pi +- 0.15" points it away), its
grasp (the handle's root) 0.135 m nearer the base."""
PLACE_JITTER = (0.03, 0.03)  # m, uniform in x and in y about each centre
PAN_YAW = 0.15  # rad, the pan's yaw uniform in +-this about 0 (the handle toward the robot)
LID_ASIDE = (-0.08, 0.27)
"""m (x, y) from the pan's centre where remove_lid sets the lid down: on the far side from the
plate, 0.28 m from the pan's axis (the lid's 13 cm radius clears the pan's rim by about 2 cm)."""
LID_CLEAR = 0.13  # m: the lid is off when its centre is at least the pan's radius plus this from the pan's axis
LID_DROP = 0.005  # m the lid is let go above the table
GRASP_RADIUS = 0.04  # m: grasp_pan done when the pan is held with the TCP this close to the handle's keypoint
ON_PLATE = 0.8  # pour_food's and the task's threshold (20 of 25 pieces)
UPRIGHT = math.radians(30)  # a pan let go counts as not dropped while this close to level
AT_REST = 0.05  # m/s: the lid set down is at rest below this speed

TABLE_Z = 0.0
"""The table's height, the robot's knowledge of its workspace."""
LIFT = 0.20
"""m straight up with the pan before it is carried: held at its handle's root, the pan turns 25-30
degrees in the fingers, its far side down, once off the table (the grasp-slip measurement), and
its far rim hangs about 11 cm below the TCP (a 10 cm lift dragged the plate 15 cm)."""
TURN_PIECES = 6  # the hand turns the pan's heading, in place, in this many pieces
POUR_ANGLE = math.radians(75)
"""rad the hand tips about the TCP, the pan's far side down: with the 25-30 degrees it turns in the
fingers the pan tips about 100 degrees, past the 65 at which the pieces roll off its flared far
wall."""
POUR_PIECES = 10  # the tip goes in this many pieces (7.5 degrees each)
POUR_HOLD = 20  # control steps (1 s) held tipped
PIVOT_BEYOND = -0.045
"""m along the heading from the perceived plate ``center`` to the TCP where it tips (negative: on
the near side): the tipped pan's far rim, where the pieces leave, then lies over the plate."""
PIVOT_ABOVE = 0.30
"""m: the TCP this far above the perceived plate ``center`` (the plate's rim top) where it tips: the
tipped pan's rim, about 26 cm below the TCP, passes 4 cm over the plate."""
PIVOT_BACK = 0.26
"""m from the pan's lip back to the point it tips about (at the lip's height): the TCP (the library
pan held at its handle's root: its far rim 0.26 m along the handle)."""
NOMINAL_LIP = (0.26, 0.0, -0.009)
"""m, the TCP frame: where the lip is when no tool point was measured, or the measured one lies
further than ``TOOL_REACH``: along the handle (the TCP's x) across the pan, 9 mm up (the TCP's z
points down; the library pan held at its ``handle``)."""
TOOL_REACH = 0.32  # m: a measured tool point further than this from the TCP is not on the held pan
LID_OFFSET = ((LID_ASIDE[0], -LID_ASIDE[1], 0.035), (1.0, 0.0, 0.0, 0.0))
"""remove_lid's nominal keypoint in grasp_lid's end TCP frame (pointing down: its x is the world's
x, its y the world's -y, its z down): ``LID_ASIDE`` over, and 3.5 cm down (the lid from the pan's
rim onto the table)."""


def _unit_xy(v: torch.Tensor) -> torch.Tensor:
    v = v.clone()
    v[..., 2] = 0.0
    return v / torch.linalg.norm(v, dim=-1, keepdim=True).clamp(min=1e-9)


def lift_transition(previous, tcp_p, tcp_q, pos, quat, memory) -> list[Waypoint]:
    """pour_food's transition from the grasp: the pan lifted ``LIFT`` straight up, fingers closed,
    in pieces (off the table and clear of the plate before it turns and moves)."""
    up = torch.zeros_like(tcp_p)
    up[:, 2] = LIFT
    return [Waypoint(tcp_p, tcp_q, CLOSED, hold=4), *line(tcp_p, tcp_p + up, tcp_q, CLOSED, 0.04, tol=0.015)]


def pour_geometry(pos: torch.Tensor, memory: dict):
    """(pivot [N, 3], TCP start [N, 3], hand quat [N, 4], tip axis [N, 3], turn [N] rad) of the pour
    for the perceived plate ``center`` ``pos``, from what grasp_pan did: its end TCP pose and the
    tool point it measured (else ``NOMINAL_LIP``). The hand turns about the vertical by ``turn``
    so that the handle points along ``d``, across the line from the robot's base to the plate
    (counter-clockwise), the pan's lip ``PIVOT_BACK`` beyond the pivot along ``d``; the tip turns
    about ``up x d`` (the far side down)."""
    g = memory.get("grasp_pan")
    if g is None:
        raise KeyError("pour_food acts with the pan grasped by grasp_pan: no grasp_pan in the episode's memory")
    q0 = g.tcp_quat.to(pos)
    d = _unit_xy(torch.stack([-pos[:, 1], pos[:, 0], torch.zeros_like(pos[:, 0])], -1))
    x0 = _unit_xy(quat_to_matrix(q0)[..., :, 0])
    turn = torch.atan2(d[:, 1], d[:, 0]) - torch.atan2(x0[:, 1], x0[:, 0])
    turn = torch.atan2(torch.sin(turn), torch.cos(turn))
    q1 = quat_mul(yaw_quat(turn), q0)
    lip_tcp = torch.tensor(NOMINAL_LIP, dtype=pos.dtype).expand(len(pos), 3)
    if g.tool_offset is not None:  # measured, where it lies within reach of the TCP
        off = g.tool_offset.to(pos)
        lip_tcp = torch.where(torch.linalg.norm(off, dim=-1, keepdim=True) <= TOOL_REACH, off, lip_tcp)
    lip_rel = (quat_to_matrix(q1) @ lip_tcp[..., None])[..., 0]
    up = torch.zeros_like(pos)
    up[:, 2] = 1.0
    pivot = pos + PIVOT_BEYOND * d + PIVOT_ABOVE * up
    start = pivot + PIVOT_BACK * d - lip_rel
    axis = torch.cross(up, d, dim=-1)  # a turn about up x d takes d down: the far side goes down
    return pivot, start, q1, axis, turn


def tipped(pivot, start, q1, axis, angle: float):
    """The TCP pose with the held pan turned ``angle`` rad about the pivot."""
    r = axis_angle_to_quat(axis, torch.full((len(pivot),), float(angle), dtype=pivot.dtype))
    R = quat_to_matrix(r)
    return pivot + (R @ (start - pivot)[..., None])[..., 0], quat_mul(r, q1)


def _carry(tcp0: torch.Tensor, start: torch.Tensor, q1: torch.Tensor) -> list[Waypoint]:
    """From above the grasp (``LIFT`` up) to the pour's start, level, in pieces of at most 5 cm."""
    top = tcp0.clone()
    top[:, 2] += LIFT
    w = line(top, start, q1, CLOSED, 0.05, tol=0.02, max_steps=25)
    w[-1].tol, w[-1].max_steps = 0.01, 40
    return w


def pour_motion(pos: torch.Tensor, quat: torch.Tensor, memory: dict) -> list[Waypoint]:
    """pour_food's waypoints for the perceived plate ``center`` (:func:`pour_geometry`): the hand
    turns the lifted pan's heading in place (``TURN_PIECES``), carries it over the plate, tips it
    ``POUR_ANGLE`` in ``POUR_PIECES`` pieces, holds ``POUR_HOLD`` steps and tips it back."""
    pivot, start, q1, axis, turn = pour_geometry(pos, memory)
    g = memory["grasp_pan"]
    q0, top = g.tcp_quat.to(pos), g.tcp_pos.to(pos).clone()
    top[:, 2] += LIFT
    w = [Waypoint(top, quat_mul(yaw_quat(turn * (i / TURN_PIECES)), q0), CLOSED, 0.02, 15, rot_tol=0.1)
         for i in range(1, TURN_PIECES + 1)]
    w += _carry(memory["grasp_pan"].tcp_pos.to(pos), start, q1)
    w.append(Waypoint(start, q1, CLOSED, hold=6))
    for i in range(1, POUR_PIECES + 1):
        p, q = tipped(pivot, start, q1, axis, POUR_ANGLE * i / POUR_PIECES)
        w.append(Waypoint(p, q, CLOSED, 0.015, 12, rot_tol=0.1))
    w.append(Waypoint(p, q, CLOSED, hold=POUR_HOLD))
    for i in range(POUR_PIECES - 1, -1, -1):
        p, q = tipped(pivot, start, q1, axis, POUR_ANGLE * i / POUR_PIECES)
        w.append(Waypoint(p, q, CLOSED, 0.015, 12, rot_tol=0.1))
    return w + [Waypoint(start, q1, CLOSED, hold=6)]


# ------------------------------------------------------------------ reward state
REWARD_STATE = (
    Quantity("lid_grasped", "[N]", "bool", "the gripper holds the pan's lid", read=lambda e, _: e.grasped(e.lid)),
    Quantity("pan_grasped", "[N]", "bool", "the gripper holds the pan", read=lambda e, _: e.grasped(e.pan)),
    Quantity("tcp_to_lid", "[N]", "m", "from the TCP (between the fingertips) to the nearest point of the lid's "
             "surface", read=lambda e, _: e.tcp_to("pan_lid")),
    Quantity("tcp_to_handle", "[N]", "m", "from the TCP to the nearest point of the pan handle's surface",
             read=lambda e, _: e.tcp_to("handle")),
    Quantity("lid_from_pan", "[N]", "m", "the lid's centre from the pan's axis, horizontally",
             read=lambda e, _: e.lid_from_pan()),
    Quantity("pan_radius", "scalar", "m", "the pan's rim radius", read=lambda e, _: e.pan_radius),
    Quantity("food_on_plate", "[N]", "fraction", "the share of the food's pieces on the plate",
             read=lambda e, _: e.food_fractions()["on_plate"]),
    Quantity("food_in_pan", "[N]", "fraction", "the share of the pieces still in the pan",
             read=lambda e, _: e.food_fractions()["in_pan"]),
    Quantity("food_spilled", "[N]", "fraction", "the share of the pieces in neither the pan nor on the plate",
             read=lambda e, _: e.food_fractions()["spilled"]),
    TCP_POS,
)
"""What a reward of Pour Food may read (:mod:`roboseek_ms.rewardgen.runtime`)."""


@state_reward(REWARD_STATE)
def reward_grasp_lid(s):
    """Held, plus a kernel of the fingers' distance to the lid."""
    return s.lid_grasped.float() + 0.5 * (1 - torch.tanh(s.tcp_to_lid / 0.05))


@state_reward(REWARD_STATE)
def reward_remove_lid(s):
    """How far the lid is from the pan (capped where it is off), plus a bonus once it is let go."""
    off = (s.lid_from_pan / (s.pan_radius + LID_CLEAR)).clamp(max=1.0)
    return off + 0.5 * off * (~s.lid_grasped).float()


@state_reward(REWARD_STATE)
def reward_grasp_pan(s):
    """Held, plus a kernel of the fingers' distance to the handle."""
    return s.pan_grasped.float() + 0.5 * (1 - torch.tanh(s.tcp_to_handle / 0.05))


@state_reward(REWARD_STATE)
def reward_pour_food(s):
    """The share of the food on the plate less the share spilled."""
    return s.food_on_plate - s.food_spilled


def pan_handle_and_lip(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(handle, lip) [3] each, in the frame of a pan's surface points ``pts`` [M, 3]: the handle's
    root (1.1 cm out past the rim along the handle, at the median height of its surface there) and
    the far rim's top across the pan from it. The handle runs from the round body toward the
    surface point furthest from the centroid; the body's radius is half its width across that
    direction, its centre that radius in from the far rim; the direction is then refined as the
    mean of the points more than 2 cm outside the body. On the library pan: 1 mm from its own
    ``handle`` keypoint (``tests/test_package_keypoints.py``)."""
    c = pts.mean(0)
    xy = pts[:, :2] - c[:2]
    d = xy[np.argmax(np.linalg.norm(xy, axis=1))]
    d = d / np.linalg.norm(d)
    for _ in range(2):
        e = np.array([-d[1], d[0]])
        s, t = xy @ d, xy @ e
        body = s <= np.percentile(s, 60)
        r = (t[body].max() - t[body].min()) / 2
        b = d * (s.min() + r) + e * (t[body].max() + t[body].min()) / 2
        out = np.linalg.norm(xy - b, axis=1) > r + 0.02
        d = (xy[out] - b).mean(0)
        d = d / np.linalg.norm(d)
    rel = xy - b
    along, across = rel @ d, rel @ np.array([-d[1], d[0]])
    ring = (along > r + 0.005) & (along < r + 0.025) & (np.abs(across) < 0.03)
    z = float(np.median(pts[ring, 2])) if ring.any() else float(c[2])
    root = c[:2] + b + d * (r + 0.011)
    rim = c[:2] + b - d * r
    return np.array([root[0], root[1], z]), np.array([rim[0], rim[1], float(pts[:, 2].max())])


@register_env(ENV_ID, max_episode_steps=1200)
class PourFoodEnv(RoboSeekTaskEnv):
    """
    **Task description:** the Kinova Gen3 lifts the lid off the pan by its knob and sets it down on
    the table beside the pan, grasps the pan by its handle and pours the food in it out onto the
    plate.

    **Steps** (``task_steps``, in order): ``grasp_lid`` (perceived: the lid's ``knob``, top-down),
    ``remove_lid`` (derived in grasp_lid's end TCP frame: ``LID_ASIDE`` over and down onto the
    table, let go), ``grasp_pan`` (perceived: the pan's ``handle``, top-down, the fingers closing
    across its root), ``pour_food`` (perceived: the plate's ``center``; a tool step: the pan's
    ``lip``, its far rim, measured in the hand once the grasp closed, places the TCP
    ``PIVOT_ABOVE`` over the plate, the pan's heading across the line from the robot to the
    plate, and the hand tips the pan ``POUR_ANGLE`` forward in pieces, holds, and tips it back).

    **Randomizations:** the pan's and the plate's x/y (``PLACE_JITTER`` about ``PAN_AT`` and
    ``PLATE_AT``), the pan's yaw (``PAN_YAW``, the handle toward the robot) and the plate's, the
    food's layout in the pan, the robot's rest pose plus small joint noise. Proxy-real also draws
    the objects' and the robot's physics per episode, and the food's friction and mass (x 0.8-1.2
    each).

    **Success conditions:** the lid off the pan (its centre at least the pan's radius plus
    ``LID_CLEAR`` from the pan's axis), at least ``ON_PLATE`` of the food's pieces on the plate, the
    pan not dropped (held, or standing level).

    **Observations:** agent state, ``tcp_pose``, ``step_index`` and the ground-truth ``pan_pose``,
    ``lid_pose``, ``plate_pose`` and ``food_on_plate`` (for training and tests; a method in
    proxy-real sees none).
    """

    SPEC = SPEC
    REWARD_STATE = REWARD_STATE
    SUPPORTED_ROBOTS = list(SPEC.robots)
    TASK_CAMERA = ([0.1, -0.6, 0.85], [0.5, 0.02, 0.03])
    RENDER_CAMERA = ([0.05, -1.0, 0.8], [0.5, 0.02, 0.08])
    DERIVED_KEYPOINTS = {"pan": ("lip",), "pan_lid": ("lid_rest",), "plate": ()}
    KEYPOINT_ALIASES = {"pan_lid": {"knob": ("knob", "top")}, "plate": {"center": ("center",)}}
    """A reconstructed package has ``top`` and ``center`` only: a method that registers one reads the
    knob at the lid's ``top``; the pan's ``handle`` and ``lip`` it finds on the pan's surface
    (:meth:`package_keypoints`). The handle was aliased to the pan's ``center`` before: the
    registrations that passed (4 of 10 proxy-real trials) sent the grasp to the middle of the pan,
    88-247 mm from the handle."""

    def __init__(self, *args, robot_uids: str = "kinova_gen3", placement_jitter: tuple = PLACE_JITTER,
                 food: GranularSpec = FOOD, **kwargs):
        jit = tuple(float(x) for x in np.broadcast_to(np.asarray(placement_jitter, dtype=float), (2,)))
        if not all(0.0 <= x <= 0.05 for x in jit):
            raise ValueError(f"{ENV_ID}: placement_jitter must be (x, y) in [0, 0.05] m, got {placement_jitter!r}")
        self.placement_jitter = jit
        self.food_spec = food
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    def _make_steps(self) -> tuple[TaskStep, ...]:
        return (
            TaskStep("grasp_lid", "pan_lid", "knob", "open_then_close", orient="down", reward=reward_grasp_lid,
                     success=lambda e: e.grasped(e.lid), budget=170, doc="the fingers closed on the lid's knob"),
            TaskStep("remove_lid", "pan_lid", "lid_rest", "release", frame="grasp_lid", offset=LID_OFFSET,
                     reward=reward_remove_lid, success=lambda e: e.lid_removed(), budget=130,
                     doc=f"the lid let go on the table, its centre at least {LID_CLEAR} m beyond the pan's rim"),
            TaskStep("grasp_pan", "pan", "handle", "open_then_close", orient="top_down_across",
                     reward=reward_grasp_pan, success=lambda e: e.pan_grasped(), budget=170,
                     doc="the fingers closed across the pan's handle, holding the pan"),
            TaskStep("pour_food", "plate", "center", "closed", tool=("pan", "lip"), motion=pour_motion,
                     transition=lift_transition, reward=reward_pour_food, budget=260,
                     success=lambda e: (e.food_fractions()["on_plate"] >= ON_PLATE) & e.pan_not_dropped(),
                     doc=f"at least {ON_PLATE:.0%} of the food on the plate, the pan not dropped"),
        )

    # ------------------------------------------------------------------ scene
    def _load_task_scene(self, options: dict):
        build_tabletop(self.scene)
        self.pan = build_asset(self.scene, self.package_dirs["pan"], name="pan",
                               initial_pose=sapien.Pose([*PAN_AT, 0.001]))
        self.lid = build_asset(self.scene, self.package_dirs["pan_lid"], name="pan_lid",
                               initial_pose=sapien.Pose([*PAN_AT, 0.1]))
        self.plate = build_asset(self.scene, self.package_dirs["plate"], name="plate",
                                 initial_pose=sapien.Pose([*PLATE_AT, 0.001]))
        self.objects = {"pan": self.pan, "pan_lid": self.lid, "plate": self.plate}
        self.food = GranularFill(self.scene, self.food_spec)
        self._geometry()
        self._surface = {"pan_lid": torch.as_tensor(surface_points(self.packages["pan_lid"]), device=self.device)}
        pan_pts = surface_points(self.packages["pan"])
        rel = pan_pts[:, :2] - np.asarray(self.pan_axis[:2])
        handle = pan_pts[np.linalg.norm(rel, axis=1) > self.pan_radius + 0.01]
        self._surface["handle"] = torch.as_tensor(handle if len(handle) else pan_pts, device=self.device)

    def _geometry(self) -> None:
        """The pan's rim radius, wall height and axis's foot (its link frame), the lid's height
        offset on the pan, the plate's radius and height: from the library's keypoints where the
        package has them, else (a reconstructed package) from its collision surface."""
        kps = self.packages["pan"]["keypoints"]
        if "rim" in kps:
            x, y, z = kps["rim"]["position"]
            self.pan_radius, self.pan_height, self.pan_axis = float(math.hypot(x, y)), float(z), (0.0, 0.0, 0.0)
        else:  # the handle runs along the frame's -x: the bowl's radius is half its extent across (y)
            pts = surface_points(self.packages["pan"]).astype(float)
            lo, hi = pts.min(0), pts.max(0)
            r = float(hi[1] - lo[1]) / 2
            self.pan_radius, self.pan_height = r, float(hi[2] - lo[2])
            self.pan_axis = (float(hi[0] - r), float((hi[1] + lo[1]) / 2), float(lo[2]))
        self.pan_wall = 0.004
        lid = self.packages["pan_lid"]
        lid_pts = surface_points(lid).astype(float)
        self.lid_lip = float((lid.get("extra") or {}).get("lip_height", 0.008))
        self.lid_bottom = float(lid_pts[:, 2].min())
        c = (lid_pts.min(0) + lid_pts.max(0)) / 2
        self.lid_axis = (float(c[0]), float(c[1]))
        self.lid_top = float(lid_pts[:, 2].max() - lid_pts[:, 2].min())
        plate = surface_points(self.packages["plate"]).astype(float)
        lo, hi = plate.min(0), plate.max(0)
        c = (lo + hi) / 2
        self.plate_axis = (float(c[0]), float(c[1]), float(lo[2]))
        self.plate_radius = float(np.linalg.norm(plate[:, :2] - c[:2], axis=1).max())
        self.plate_height = float(hi[2] - lo[2])

    def _axis_pose(self, entity, axis) -> Pose:
        off = torch.tensor([list(axis) + [0.0] * (3 - len(axis))], dtype=torch.float32,
                           device=self.device).expand(self.num_envs, 3)
        return entity.pose * Pose.create_from_pq(p=off)

    def pan_pose(self) -> Pose:
        """The world pose of the foot of the pan's axis (z up its axis)."""
        return self._axis_pose(self.pan, self.pan_axis)

    def plate_pose(self) -> Pose:
        return self._axis_pose(self.plate, self.plate_axis)

    def lid_centre(self) -> torch.Tensor:
        return self._axis_pose(self.lid, (*self.lid_axis, self.lid_bottom)).p

    def _place(self, env_idx: torch.Tensor, rng) -> None:
        b = len(env_idx)
        jx, jy = self.placement_jitter
        f32 = dict(dtype=torch.float32)
        out = {}
        for name, entity, at, ax, yaw_range in (("pan", self.pan, PAN_AT, self.pan_axis, PAN_YAW),
                                                ("plate", self.plate, PLATE_AT, self.plate_axis, math.pi)):
            p = np.stack([at[0] + rng.uniform(-jx, jx), at[1] + rng.uniform(-jy, jy), np.full(b, 0.001)], -1)
            yaw = np.asarray(rng.uniform(-yaw_range, yaw_range)).reshape(b)
            c, s = np.cos(yaw), np.sin(yaw)
            origin = p - np.stack([c * ax[0] - s * ax[1], s * ax[0] + c * ax[1], np.full(b, ax[2])], -1)
            entity.set_pose(Pose.create_from_pq(p=torch.as_tensor(origin, **f32), q=yaw_quat(torch.as_tensor(yaw, **f32))))
            entity.set_linear_velocity(torch.zeros(b, 3))
            entity.set_angular_velocity(torch.zeros(b, 3))
            out[name] = (p, yaw)
        # the lid on the pan, centred, its disc on the rim (its lip inside the wall)
        pan_p, pan_yaw = out["pan"]
        c, s = np.cos(pan_yaw), np.sin(pan_yaw)
        lx, ly = self.lid_axis
        lid_o = pan_p - np.stack([c * lx - s * ly, s * lx + c * ly, np.zeros(b)], -1)
        lid_o[:, 2] = pan_p[:, 2] + self.pan_height - self.lid_lip - self.lid_bottom + 0.001
        self.lid.set_pose(Pose.create_from_pq(p=torch.as_tensor(lid_o, **f32), q=yaw_quat(torch.as_tensor(pan_yaw, **f32))))
        self.lid.set_linear_velocity(torch.zeros(b, 3))
        self.lid.set_angular_velocity(torch.zeros(b, 3))
        seeds = np.asarray(rng.randint(0, 2 ** 31 - 1)).reshape(b)
        pos = np.stack([self.food.layout(pan_p[i, :2], self.pan_radius - self.pan_wall, pan_p[i, 2] + 0.005,
                                         seed=int(seeds[i])) for i in range(b)])
        self.food.set_positions(pos, env_idx)
        self.placements = {"pan_pos": pan_p, "pan_yaw": pan_yaw, "plate_pos": out["plate"][0],
                           "plate_yaw": out["plate"][1], "food_seed": seeds}

    def _draw_physics(self, env_idx, rng) -> None:
        """The base's draws, then the food's friction and mass (x 0.8-1.2 each) per sub-scene."""
        super()._draw_physics(env_idx, rng)
        b = len(env_idx)
        fs = np.asarray(rng.uniform(0.8, 1.2, size=b)).reshape(b)
        ms = np.asarray(rng.uniform(0.8, 1.2, size=b)).reshape(b)
        for i, e in enumerate(torch.as_tensor(env_idx).tolist()):
            self.food.set_physics(e, float(fs[i]), float(ms[i]))
        self.world_params["physics"] |= {"food_friction_scale": fs.tolist(), "food_mass_scale": ms.tolist()}

    # ------------------------------------------------------------------ keypoints
    @classmethod
    def package_keypoints(cls, obj: str, pkg: dict) -> dict:
        """A pan package without ``handle`` or ``lip`` (a reconstruction) gets them from its surface
        (:func:`pan_handle_and_lip`)."""
        if obj != "pan":
            return {}
        kps = pkg["keypoints"]
        if "handle" in kps and "lip" in kps:
            return {}
        handle, lip = pan_handle_and_lip(surface_points(pkg, n=4096).astype(float))
        link, down = pkg["links"][0]["name"], np.array([0.0, 1.0, 0.0, 0.0])
        return {k: (link, v, down) for k, v in (("handle", handle), ("lip", lip)) if k not in kps}

    def derived_keypoint(self, obj: str, name: str):
        """``lip``: the pan's far rim, across the pan from the handle (the tool point the pour places
        over the plate); ``lid_rest``: the TCP pose on the knob with the lid set down on the
        table ``LID_ASIDE`` from the pan's centre (ground truth of what remove_lid aims at)."""
        pan = self.pan_pose()
        if obj == "pan" and name == "lip":
            R = quat_to_matrix(pan.q)
            local = torch.zeros(self.num_envs, 3, device=self.device)
            local[:, 0] = self.pan_radius
            local[:, 2] = self.pan_height
            return pan.p + (R @ local[..., None])[..., 0], pan.q
        if obj == "pan_lid" and name == "lid_rest":
            kp, kq = self.keypoint_pose("pan_lid", "knob")
            lid = self.lid_centre()
            p = kp.clone()
            p[:, 0] = pan.p[:, 0] + LID_ASIDE[0] + (kp[:, 0] - lid[:, 0])
            p[:, 1] = pan.p[:, 1] + LID_ASIDE[1] + (kp[:, 1] - lid[:, 1])
            p[:, 2] = TABLE_Z + (kp[:, 2] - lid[:, 2]) + LID_DROP
            return p, kq
        raise KeyError(f"{ENV_ID}: no derived keypoint {name!r} of {obj!r}; valid: {self.DERIVED_KEYPOINTS.get(obj, ())}")

    # ------------------------------------------------------------------ state
    def tcp_to(self, what: str) -> torch.Tensor:
        """m from the TCP to the nearest point of the lid's (``pan_lid``) or the handle's surface."""
        entity = self.lid if what == "pan_lid" else self.pan
        return self._memoised(("tcp_to", what), lambda: distance_to_points(
            self.agent.tcp_pose.p, entity.pose.to_transformation_matrix(), self._surface[what])).clone()

    def lid_from_pan(self) -> torch.Tensor:
        return torch.linalg.norm((self.lid_centre() - self.pan_pose().p)[:, :2], dim=-1)

    def lid_removed(self) -> torch.Tensor:
        """The judge's remove_lid: the lid let go, off the pan by ``LID_CLEAR``, level and at rest."""
        off = self.lid_from_pan() >= self.pan_radius + LID_CLEAR
        still = torch.linalg.norm(self.lid.get_linear_velocity(), dim=-1) <= AT_REST
        return off & ~self.grasped(self.lid) & upright(self.lid.pose.q, UPRIGHT) & still

    def pan_grasped(self) -> torch.Tensor:
        """The judge's grasp_pan: the pan held, the TCP within ``GRASP_RADIUS`` of the handle's keypoint."""
        hp, _ = self.keypoint_pose("pan", "handle")
        return (torch.linalg.norm(self.agent.tcp_pose.p - hp, dim=-1) <= GRASP_RADIUS) & self.grasped(self.pan)

    def pan_not_dropped(self) -> torch.Tensor:
        return self.grasped(self.pan) | upright(self.pan.pose.q, UPRIGHT)

    def pan_tilt(self) -> torch.Tensor:
        return tilt(self.pan.pose.q)

    def food_fractions(self) -> dict[str, torch.Tensor]:
        """{"on_plate", "in_pan", "spilled"}: [N] shares of the pieces on the plate (within its
        radius, from its bottom to 3 cm over its rim), in the pan (within its wall, from its bottom
        to its rim) and in neither."""
        def f():
            pts = self.food.positions()
            plate, pan = self.plate_pose(), self.pan_pose()
            on_plate = points_in_cylinder(pts, plate.p, plate.q, self.plate_radius, -0.005, self.plate_height + 0.03)
            in_pan = points_in_cylinder(pts, pan.p, pan.q, self.pan_radius - self.pan_wall + 1e-3, 0.0,
                                        self.pan_height + 0.005)
            return {"on_plate": fraction(on_plate), "in_pan": fraction(in_pan & ~on_plate),
                    "spilled": fraction(spilled(on_plate, in_pan))}

        return {k: v.clone() for k, v in self._memoised("food", f).items()}

    # ------------------------------------------------------------------ task
    def _evaluate_task(self) -> dict[str, torch.Tensor]:
        m = self.food_fractions()
        held = self.grasped(self.pan)
        not_dropped = held | upright(self.pan.pose.q, UPRIGHT)
        lid_off = self.lid_from_pan() >= self.pan_radius + LID_CLEAR
        success = lid_off & (m["on_plate"] >= ON_PLATE) & not_dropped
        return {"success": success, "food_on_plate": m["on_plate"], "food_in_pan": m["in_pan"],
                "food_spilled": m["spilled"], "lid_off": lid_off, "pan_held": held, "pan_not_dropped": not_dropped}

    def _task_obs(self) -> dict[str, torch.Tensor]:
        return dict(pan_pose=self.pan.pose.raw_pose, lid_pose=self.lid.pose.raw_pose,
                    plate_pose=self.plate.pose.raw_pose, food_on_plate=self.food_fractions()["on_plate"][:, None])

"""RoboSeek-ScoopCereal-v1 (Kinova Gen3): pick up the spoon, scoop cereal from the cereal bowl,
carry it over the bowl beside it and dump it there (the paper's "Scoop Cereal": "scoop cereal into
a bowl using a spoon"; tasks.md, 4.7).

The cereal is a :class:`~roboseek_ms.tasks.granular.GranularFill` of 150 spheres of 4.5 mm, 0.1 g
(tasks.md, 3.3: the library's 60 pieces, one layer, gave nothing per scoop), laid out in the
cereal bowl each episode. The scoop and the dump are tool steps: the held spoon's bowl (its
``scoop`` keypoint, measured in the TCP frame once the grasp closed) goes tip-down into the pile,
drags while it levels, lifts tipped up (:func:`~roboseek_ms.tasks.motion.scoop`), and is carried
over the target bowl and rolled over to let the load fall (:func:`dump_motion`).
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import sapien
import torch
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.pose import Pose

from roboseek_ms.reconstruct.objects import granular_positions
from roboseek_ms.rewardgen.runtime import Quantity, state_reward
from roboseek_ms.tasks.assets import build_asset
from roboseek_ms.tasks.base import RoboSeekTaskEnv, TaskSpec
from roboseek_ms.tasks.granular import GranularFill, GranularSpec
from roboseek_ms.tasks.motion import CLOSED, OPEN, Waypoint, line, pitched, scoop, step_motion, tcp_for_tool
from roboseek_ms.tasks.objects import surface_points
from roboseek_ms.tasks.predicates import count, fraction, points_in_cylinder, points_in_spoon, spilled, upright
from roboseek_ms.tasks.rewards import TCP_POS, distance_to_points
from roboseek_ms.tasks.scene import build_tabletop
from roboseek_ms.tasks.steps import TaskStep
from roboseek_ms.utils.geometry import axis_angle_to_quat, matrix_to_quat, quat_mul, quat_to_matrix, yaw_quat

ENV_ID = "RoboSeek-ScoopCereal-v1"
CEREAL = GranularSpec("cereal", count=150, radius=0.0045, mass=1e-4, friction=(0.6, 0.5), angular_damping=0.5,
                      rgba=(0.9, 0.7, 0.3, 1.0), max_depenetration_velocity=0.3)
"""150 spheres of 4.5 mm, 0.1 g, the library cereal's friction (tasks.md, 3.3-3.4: rigid spheres
scoop only from a fill deeper than one layer; 150 gave 8-16 pieces per scoop in the spike). The
depenetration speed is bounded: unbounded, the held spoon pressed into the pile burst it (seeds 1-3:
a quarter to nine tenths of the fill thrown out, a bowl off the table); at 0.3 m/s at most 2 % of
the fill left the bowls (20 seeds, the scripted solution)."""
SPEC = TaskSpec(ENV_ID, objects=("spoon", "cereal_bowl", "bowl"), robots=("kinova_gen3",), fills=("cereal",))
SOURCE_AT, TARGET_AT, PLACE_JITTER = (0.50, -0.12), (0.50, 0.15), (0.03, 0.03)
"""m: the cereal bowl's and the target bowl's centres, and the uniform jitter (x, y) about each
(tasks.md, 4.7)."""
SPOON_AT, SPOON_JITTER, SPOON_YAW = (0.36, -0.34), 0.02, 0.2
"""m, m, rad: the spoon, its bowl away from the robot (+x), beside the cereal bowl (where
Barbecue's brush lies)."""
IN_SPOON, IN_TARGET, MAX_SPILLED = 5, 5, 0.1
"""Pieces in the spoon after the scoop, pieces in the target bowl (the dump's and the task's), and
the share of the fill that may end on the table (tasks.md, 4.7)."""
GRASP_RADIUS = 0.03  # m: grasp_spoon done when the spoon is held with the TCP this close to its grasp
PUT_BACK, PUT_BACK_TILT = 0.05, 0.2  # m, rad: place_spoon done with the spoon let go this close to where it lay, flat
LIFTED = 0.05  # m: ... once it has been this high (the spoon lying where it lay at reset is not put back)
FLOOR = 0.008  # m: the library bowls' floor (their base) over their foot
MAX_DEPENETRATION = 0.3
"""m/s: the most PhysX pushes the spoon and the cereal bowl out of an overlap per step (as the
cereal's, ``CEREAL``): unbounded, the pile the spoon pressed on threw the bowl off the table (seed 3)."""
SPOON_CONTACT_OFFSET = 0.005
"""m, on the spoon's shapes (the scene keeps ManiSkill's 0.02): at 0.02 the held spoon's 1.5 mm
bowl met the pile's first piece and the pile burst (pieces at 4 m/s, the cereal bowl thrown 4 cm,
the spoon turned 13 degrees in the fingers: measured, seed 0); a thin shape's speculative contacts
reach through it at that offset."""

CLEAR_Z = 0.2
"""m: grasp_spoon first goes level to over the spoon at this height (as Barbecue's brush: the rest
pose's hand lies over the table's middle, and the reacher's own way down may cross a bowl)."""
LIFT = 0.12  # m straight up with the spoon before it is carried to the scoop
SCOOP_BACK = 0.035
"""m: the scoop enters this far from the perceived middle of the cereal bowl toward the robot
(tasks.md, 4.7)."""
TIP_OVER_FLOOR = (0.007, 0.004)
"""m: the spoon's lowest point (its tip, tipped down) over the cereal bowl's floor at the entry and at
the drag's end (tasks.md, 3.3: 4 mm at the end; the spoon pressed into the floor jams between it and
the fingers and throws the bowl: a tip 1 mm under the floor threw it 13 cm, seed 1)."""
SPOON_TIP = (0.028, 0.0045)
"""m: the spoon's tip from its bowl point: ahead along the spoon, and under it (the library spoon's
bowl, 26-30 mm in half-length, its point 4.5 mm over its bottom; the task designer's knowledge)."""
INSIDE_OVER_FLOOR = 0.023
"""m: the perceived ``inside`` point of a bowl lies this far over its floor (the library bowls'
``inside`` at 60 % of their height: 2.2-2.8 cm over the floor; the task designer's knowledge, CEM
refines the perceived point)."""
DIP = math.radians(45)  # rad tip-down at the entry
DRAG = 0.065  # m dragged along the heading
LEVEL_TO = math.radians(25)
"""rad tip-down still at the drag's end: level (0), the hand 9 cm behind the spoon's bowl sat low
enough for the pads to meet the bowl's near wall (the library cereal bowl)."""
SCOOP_LIFT = 0.12  # m up after the drag
LIFT_TILT = math.radians(-10)  # rad: tipped up while it lifts (the load stays)
DUMP_ABOVE = 0.05  # m: the spoon's bowl point this far over the perceived ``inside`` point of the target bowl
DUMP_ROLL = math.radians(95)
"""rad the spoon is rolled about its own axis to let its load fall (its bowl then faces sideways;
at 120 degrees the wrist came within 2 cm of the target bowl's rim: the reach search)."""
DUMP_PIECES = 12
DUMP_HOLD = 20  # control steps (1 s) held rolled
CARRY_Z = 0.16  # m: the spoon's bowl point carried at least this high between the bowls
NOMINAL_TOOL = (0.09, 0.0, 0.0225)
"""m: where the spoon's bowl point is in the TCP frame when none was measured, or the measured one
lies further than ``TOOL_REACH`` from the TCP: ahead along the TCP's x, below it (the library spoon
held at its grasp)."""
TOOL_REACH, TOOL_MIN = 0.15, 0.04
"""m: a measured tool point further than ``TOOL_REACH`` from the TCP is not on the held spoon, and
one nearer than ``TOOL_MIN`` is not its bowl (the library spoon's lies 9 cm ahead of its grasp): a
registered reconstruction has no ``scoop`` and answers it with its ``top``, over the grip."""


def _unit_xy(v: torch.Tensor) -> torch.Tensor:
    v = v.clone()
    v[..., 2] = 0.0
    return v / torch.linalg.norm(v, dim=-1, keepdim=True).clamp(min=1e-9)


def grasp_motion(pos: torch.Tensor, quat: torch.Tensor, memory: dict) -> list[Waypoint]:
    """grasp_spoon's waypoints: over the grasp at ``CLEAR_Z``, then the open-then-close default."""
    above = pos.clone()
    above[:, 2] = torch.clamp(above[:, 2], min=CLEAR_Z)
    default = SimpleNamespace(motion=None, gripper="open_then_close")
    return [Waypoint(above, quat, OPEN, 0.03, 80), *step_motion(default, pos, quat, memory)]


def lift_transition(previous, tcp_p, tcp_q, pos, quat, memory) -> list[Waypoint]:
    """scoop's transition from the grasp: the spoon lifted ``LIFT`` straight up, fingers closed."""
    up = torch.zeros_like(tcp_p)
    up[:, 2] = LIFT
    return [Waypoint(tcp_p, tcp_q, CLOSED, hold=4), *line(tcp_p, tcp_p + up, tcp_q, CLOSED, 0.04, tol=0.015)]


def tool_offset(memory: dict, like: torch.Tensor) -> torch.Tensor:
    """[N, 3] the spoon's bowl point in the TCP frame: the one grasp_spoon measured, where it lies
    between ``TOOL_MIN`` and ``TOOL_REACH`` from the TCP, else ``NOMINAL_TOOL``."""
    g = memory.get("grasp_spoon")
    if g is None:
        raise KeyError("scoop and dump act with the spoon grasped by grasp_spoon: no grasp_spoon in the episode's memory")
    t = torch.tensor(NOMINAL_TOOL, dtype=like.dtype).expand(len(like), 3).clone()
    if g.tool_offset is not None:
        m = g.tool_offset.to(like)
        d = torch.linalg.norm(m, dim=-1, keepdim=True)
        t = torch.where((d <= TOOL_REACH) & (d >= TOOL_MIN), m, t)
    return t


def level_hand(heading: torch.Tensor) -> torch.Tensor:
    """[N, 4] the hand pointing down, its x along ``heading`` [N, 3] (so the spoon held along the
    TCP's x lies level, pointing along it)."""
    down = torch.zeros_like(heading)
    down[:, 2] = -1.0
    y = torch.cross(down, heading, dim=-1)
    return matrix_to_quat(torch.stack([heading, y, down], -1))


def scoop_geometry(pos: torch.Tensor, memory: dict):
    """(entry [N, 3], heading [N, 3], level hand quat [N, 4], tool offset [N, 3]) of the scoop for
    the perceived ``inside`` point ``pos`` of the cereal bowl: the heading from the robot's base
    toward the bowl, the entry ``SCOOP_BACK`` short
    of the middle along it, its tip ``TIP_OVER_FLOOR[0]`` over the floor the task expects under
    ``pos`` (``INSIDE_OVER_FLOOR`` down) with the spoon tipped ``DIP``."""
    t = tool_offset(memory, pos)
    heading = _unit_xy(pos)  # from the robot's base (the world's origin, where the task stands it)
    entry = pos - SCOOP_BACK * heading
    entry[:, 2] = pos[:, 2] - INSIDE_OVER_FLOOR + tool_over_tip(DIP) + TIP_OVER_FLOOR[0]
    return entry, heading, level_hand(heading), t


def tool_over_tip(tipped: float) -> float:
    """m the spoon's bowl point lies over its tip with the spoon tipped ``tipped`` rad down
    (``SPOON_TIP``)."""
    return SPOON_TIP[0] * math.sin(tipped) + SPOON_TIP[1] * math.cos(tipped)


def scoop_motion(pos: torch.Tensor, quat: torch.Tensor, memory: dict) -> list[Waypoint]:
    """scoop's waypoints (:func:`scoop_geometry`, :func:`~roboseek_ms.tasks.motion.scoop`): tip-down
    ``DIP`` at the entry, the drag ``DRAG`` along the heading while it levels to ``LEVEL_TO``, its
    tip coming to ``TIP_OVER_FLOOR[1]`` over the floor, the lift ``SCOOP_LIFT`` tipping to ``LIFT_TILT``."""
    entry, heading, q0, t = scoop_geometry(pos, memory)
    drop = (tool_over_tip(DIP) + TIP_OVER_FLOOR[0]) - (tool_over_tip(LEVEL_TO) + TIP_OVER_FLOOR[1])
    w = scoop(entry, heading, q0, t, DIP, DRAG, drop, LEVEL_TO, SCOOP_LIFT, LIFT_TILT)
    return w + [Waypoint(w[-1].pos, w[-1].quat, CLOSED, hold=6)]


def rolled(level_quat: torch.Tensor, heading: torch.Tensor, tilt: float, angle) -> torch.Tensor:
    """The hand holding the spoon tipped ``tilt`` (:func:`pitched`), rolled ``angle`` rad about the
    heading (the spoon's own axis)."""
    a = torch.as_tensor(angle, dtype=heading.dtype).expand(len(heading)).clone()
    return quat_mul(axis_angle_to_quat(heading, a), pitched(level_quat, heading, tilt))


def dump_motion(pos: torch.Tensor, quat: torch.Tensor, memory: dict) -> list[Waypoint]:
    """dump's waypoints for the perceived ``inside`` point of the target bowl: the spoon (tipped up
    ``LIFT_TILT`` as the scoop left it, the same heading) carried at ``CARRY_Z`` to over it, down
    to ``DUMP_ABOVE`` over the point, rolled ``DUMP_ROLL`` about its axis in ``DUMP_PIECES``
    pieces, held ``DUMP_HOLD`` steps, rolled back and lifted."""
    g = memory.get("scoop")
    t = tool_offset(memory, pos)
    if g is not None:
        heading = _unit_xy(quat_to_matrix(g.tcp_quat.to(pos))[..., :, 0])
    else:
        heading = _unit_xy(pos)
    q0 = level_hand(heading)
    tool = pos.clone()
    tool[:, 2] += DUMP_ABOVE
    over = tool.clone()
    over[:, 2] = torch.clamp(over[:, 2] + 0.05, min=CARRY_Z)
    qc = rolled(q0, heading, LIFT_TILT, 0.0)
    w = [Waypoint(tcp_for_tool(over, t, qc), qc, CLOSED, 0.015, 80),
         Waypoint(tcp_for_tool(tool, t, qc), qc, CLOSED, 0.01, 30)]
    for i in range(1, DUMP_PIECES + 1):
        q = rolled(q0, heading, LIFT_TILT, DUMP_ROLL * i / DUMP_PIECES)
        w.append(Waypoint(tcp_for_tool(tool, t, q), q, CLOSED, 0.015, 15, rot_tol=0.1))
    w.append(Waypoint(w[-1].pos, w[-1].quat, CLOSED, hold=DUMP_HOLD))
    for i in range(DUMP_PIECES - 1, -1, -1):
        q = rolled(q0, heading, LIFT_TILT, DUMP_ROLL * i / DUMP_PIECES)
        w.append(Waypoint(tcp_for_tool(tool, t, q), q, CLOSED, 0.015, 15, rot_tol=0.1))
    return w + [Waypoint(tcp_for_tool(over, t, qc), qc, CLOSED, 0.02, 30)]


# ------------------------------------------------------------------ reward state
REWARD_STATE = (
    Quantity("grasped", "[N]", "bool", "the gripper holds the spoon", read=lambda e, _: e.grasped(e.spoon)),
    Quantity("tcp_to_surface", "[N]", "m", "from the TCP (between the fingertips) to the nearest point of the "
             "spoon's surface", read=lambda e, _: e.tcp_to_spoon()),
    Quantity("in_spoon", "[N]", "count", "how many cereal pieces lie in the spoon's bowl",
             read=lambda e, _: e.cereal_counts()["in_spoon"].float()),
    Quantity("in_target", "[N]", "count", "how many cereal pieces lie in the target bowl",
             read=lambda e, _: e.cereal_counts()["in_target"].float()),
    Quantity("spilled", "[N]", "fraction", "the share of the cereal in neither bowl nor the spoon (on the table)",
             read=lambda e, _: e.cereal_spilled()),
    Quantity("spoon_from_start", "[N]", "m", "how far the spoon is from where the episode laid it on the table",
             read=lambda e, _: e.spoon_from_start()),
    TCP_POS,
)
"""What a reward of Scoop Cereal may read (:mod:`roboseek_ms.rewardgen.runtime`)."""


@state_reward(REWARD_STATE)
def reward_grasp_spoon(s):
    """Held, plus a kernel of the fingers' distance to the spoon."""
    return s.grasped.float() + 0.5 * (1 - torch.tanh(s.tcp_to_surface / 0.05))


@state_reward(REWARD_STATE)
def reward_scoop(s):
    """The pieces in the spoon over a full load (16), less the share spilled."""
    return (s.in_spoon / 16.0).clamp(max=1.0) - s.spilled


@state_reward(REWARD_STATE)
def reward_place_spoon(s):
    """Let go, less the spoon's distance from where it lay (capped at 30 cm)."""
    return (~s.grasped).float() - s.spoon_from_start.clamp(max=0.3)


@state_reward(REWARD_STATE)
def reward_dump(s):
    """The pieces in the target bowl over a full load (16), less the share spilled."""
    return (s.in_target / 16.0).clamp(max=1.0) - s.spilled


@register_env(ENV_ID, max_episode_steps=900)
class ScoopCerealEnv(RoboSeekTaskEnv):
    """
    **Task description:** the Kinova Gen3 picks up the spoon from the table by its raised grip,
    scoops cereal from the cereal bowl, carries it over the bowl beside it and dumps it there.

    **Steps** (``task_steps``, in order): ``grasp_spoon`` (perceived: the spoon's ``grasp`` on its
    grip, top-down, the fingers closing across it), ``scoop`` (perceived: the cereal bowl's
    ``inside``; a tool step: the spoon's ``scoop`` point, measured in the hand once the grasp
    closed, enters ``SCOOP_BACK`` short of the middle tipped ``DIP`` down, drags ``DRAG`` while
    levelling, and lifts tipped up), ``dump`` (perceived: the target bowl's ``inside``; the same
    tool point carried ``DUMP_ABOVE`` over it, the spoon rolled ``DUMP_ROLL`` about its axis, held,
    rolled back), and with ``place_spoon=True`` ``place_spoon`` (derived: the spoon put back where
    the grasp closed, in that TCP frame, and let go).

    **Randomizations:** the bowls' x/y (``PLACE_JITTER`` about ``SOURCE_AT`` and ``TARGET_AT``) and
    yaw, the spoon's x/y/yaw (about ``SPOON_AT``), the cereal's layout, the robot's rest pose plus
    small joint noise. Proxy-real also draws the objects' and the robot's physics per episode, and
    the cereal's friction and mass (x 0.8-1.2 each).

    **Success conditions:** at least ``IN_TARGET`` pieces in the target bowl, at most
    ``MAX_SPILLED`` of the fill on the table (in neither bowl nor the spoon), the spoon held (with
    ``place_spoon``: let go within ``PUT_BACK`` of where it lay, flat on the table).

    **Observations:** agent state, ``tcp_pose``, ``step_index`` and the ground-truth ``spoon_pose``,
    ``cereal_bowl_pose``, ``bowl_pose`` and ``in_target`` (for training and tests; a method in
    proxy-real sees none).
    """

    SPEC = SPEC
    REWARD_STATE = REWARD_STATE
    SUPPORTED_ROBOTS = list(SPEC.robots)
    TASK_CAMERA = ([0.82, -0.08, 0.6], [0.42, -0.08, 0.02])
    """Across the table, facing the robot (as Barbecue's): from beside the robot the arm holding the
    spoon stood between the camera and the cereal bowl, and scoop's keypoint was perceived on the
    arm (the planner, 10 of 10 proxy-real trials, 46-57 cm off)."""
    RENDER_CAMERA = ([0.1, -0.95, 0.7], [0.5, 0.0, 0.08])
    DERIVED_KEYPOINTS = {"spoon": ("rest",), "cereal_bowl": (), "bowl": ()}
    KEYPOINT_ALIASES = {"spoon": {"grasp": ("grasp", "center"), "scoop": ("scoop", "top")},
                        "cereal_bowl": {"inside": ("inside", "center")}, "bowl": {"inside": ("inside", "center")}}
    """A reconstructed package has ``top`` and ``center`` only: a method that registers one reads the
    spoon's grasp at its ``center``, a bowl's inside at its ``center``, and the spoon's bowl point at
    its ``top`` (over the grip: ``TOOL_MIN`` then falls back on ``NOMINAL_TOOL``; the env's own
    ``scoop`` on such a package comes from its surface, :meth:`_model_keypoints`)."""

    def __init__(self, *args, robot_uids: str = "kinova_gen3", placement_jitter: tuple = PLACE_JITTER,
                 cereal: GranularSpec = CEREAL, place_spoon: bool = False, **kwargs):
        jit = tuple(float(x) for x in np.broadcast_to(np.asarray(placement_jitter, dtype=float), (2,)))
        if not all(0.0 <= x <= 0.05 for x in jit):
            raise ValueError(f"{ENV_ID}: placement_jitter must be (x, y) in [0, 0.05] m, got {placement_jitter!r}")
        if not isinstance(cereal, GranularSpec):
            raise ValueError(f"{ENV_ID}: cereal must be a GranularSpec, got {cereal!r}")
        if not isinstance(place_spoon, bool):
            raise ValueError(f"{ENV_ID}: place_spoon must be True or False, got {place_spoon!r}")
        self.place_spoon = place_spoon
        self.placement_jitter = jit
        self.cereal_spec = cereal
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    def _make_steps(self) -> tuple[TaskStep, ...]:
        return (
            TaskStep("grasp_spoon", "spoon", "grasp", "open_then_close", orient="top_down_across",
                     motion=grasp_motion, reward=reward_grasp_spoon, success=lambda e: e.spoon_grasped(), budget=170,
                     doc="the fingers closed across the spoon's grip, holding it"),
            TaskStep("scoop", "cereal_bowl", "inside", "closed", tool=("spoon", "scoop"), motion=scoop_motion,
                     transition=lift_transition, reward=reward_scoop, budget=220,
                     success=lambda e: (e.cereal_counts()["in_spoon"] >= IN_SPOON) & e.spoon_lifted(),
                     doc=f"at least {IN_SPOON} cereal pieces in the spoon, lifted out of the cereal bowl"),
            TaskStep("dump", "bowl", "inside", "closed", tool=("spoon", "scoop"), motion=dump_motion,
                     reward=reward_dump, budget=220,
                     success=lambda e: e.cereal_counts()["in_target"] >= IN_TARGET,
                     doc=f"at least {IN_TARGET} cereal pieces in the target bowl"),
        ) + ((
            TaskStep("place_spoon", "spoon", "rest", "release", frame="grasp_spoon",
                     offset=((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)), reward=reward_place_spoon,
                     success=lambda e: e.spoon_put_back(), budget=130,
                     doc=f"the spoon let go on the table within {PUT_BACK * 100:.0f} cm of where it lay"),
        ) if self.place_spoon else ())

    # ------------------------------------------------------------------ scene
    def _load_task_scene(self, options: dict):
        build_tabletop(self.scene)
        self.spoon = build_asset(self.scene, self.package_dirs["spoon"], name="spoon",
                                 initial_pose=sapien.Pose([*SPOON_AT, 0.001]))
        self.source = build_asset(self.scene, self.package_dirs["cereal_bowl"], name="cereal_bowl",
                                  initial_pose=sapien.Pose([*SOURCE_AT, 0.001]))
        self.target = build_asset(self.scene, self.package_dirs["bowl"], name="bowl",
                                  initial_pose=sapien.Pose([*TARGET_AT, 0.001]))
        self.objects = {"spoon": self.spoon, "cereal_bowl": self.source, "bowl": self.target}
        for body in self.spoon._bodies:
            for shape in body.collision_shapes:
                shape.set_contact_offset(SPOON_CONTACT_OFFSET)
        for entity in (self.spoon, self.source):
            for body in entity._bodies:
                body.set_max_depenetration_velocity(MAX_DEPENETRATION)
        self.cereal = GranularFill(self.scene, self.cereal_spec)
        self._axis, self._floor = {}, {}
        self.source_radius, self.source_height = self._container("cereal_bowl")
        self.target_radius, self.target_height = self._container("bowl")
        self.spoon_bowl = spoon_bowl(self.packages["spoon"])
        self._spoon_surface = torch.as_tensor(surface_points(self.packages["spoon"]), device=self.device)
        self.spoon_start = torch.zeros(self.num_envs, 7, device=self.device)  # where the spoon lay (p, q)
        self.lifted = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)  # the spoon was ever LIFTED up

    def _container(self, obj: str) -> tuple[float, float]:
        """(rim radius, height) m of an upright bowl, its axis's foot in its link frame
        (``_axis[obj]``) and its floor over that foot (``_floor[obj]``): the library's ``rim`` keypoint
        and ``FLOOR``, else (a reconstructed package) its collision surface's extent about the middle
        of its footprint, the floor the highest surface point within 1.5 cm of the axis in its lower half."""
        kps = self.packages[obj]["keypoints"]
        if "rim" in kps:
            x, y, z = kps["rim"]["position"]
            self._axis[obj], self._floor[obj] = (0.0, 0.0, 0.0), FLOOR
            return float(math.hypot(x, y)), float(z)
        pts = surface_points(self.packages[obj]).astype(float)
        lo, hi = pts.min(0), pts.max(0)
        c = (lo + hi) / 2
        self._axis[obj] = (float(c[0]), float(c[1]), float(lo[2]))
        near = pts[(np.linalg.norm(pts[:, :2] - c[:2], axis=1) < 0.015) & (pts[:, 2] < (lo[2] + hi[2]) / 2)]
        self._floor[obj] = float(near[:, 2].max() - lo[2]) if len(near) else FLOOR
        return float(np.linalg.norm(pts[:, :2] - c[:2], axis=1).max()), float(hi[2] - lo[2])

    def container_pose(self, obj: str) -> Pose:
        """The world pose of the foot of ``obj``'s axis (z up the bowl's axis)."""
        off = torch.tensor([self._axis[obj]], dtype=torch.float32, device=self.device).expand(self.num_envs, 3)
        return self.objects[obj].pose * Pose.create_from_pq(p=off)

    def _place(self, env_idx: torch.Tensor, rng) -> None:
        b = len(env_idx)
        jx, jy = self.placement_jitter
        poses = {}
        for name, at in (("cereal_bowl", SOURCE_AT), ("bowl", TARGET_AT)):
            ax, ay, az = self._axis[name]
            p = np.stack([at[0] + rng.uniform(-jx, jx), at[1] + rng.uniform(-jy, jy), np.full(b, 0.001)], -1).reshape(b, 3)
            yaw = np.asarray(rng.uniform(-math.pi, math.pi)).reshape(b)
            c, s = np.cos(yaw), np.sin(yaw)
            origin = p - np.stack([c * ax - s * ay, s * ax + c * ay, np.full(b, az)], -1)
            self._put(self.objects[name], origin, yaw)
            poses[name] = (p, yaw)
        sp = np.stack([SPOON_AT[0] + rng.uniform(-SPOON_JITTER, SPOON_JITTER),
                       SPOON_AT[1] + rng.uniform(-SPOON_JITTER, SPOON_JITTER), np.full(b, 0.001)], -1).reshape(b, 3)
        sy = np.asarray(rng.uniform(-SPOON_YAW, SPOON_YAW)).reshape(b)
        self._put(self.spoon, sp, sy)
        idx = torch.as_tensor(env_idx, device=self.device)
        self.spoon_start[idx] = self.spoon.pose.raw_pose[idx].to(self.device)
        self.lifted[idx] = False
        seeds = np.asarray(rng.randint(0, 2 ** 31 - 1)).reshape(b)
        src = poses["cereal_bowl"][0]
        pos = np.stack([self.layout(src[i], seed=int(seeds[i])) for i in range(b)])
        self.cereal.set_positions(pos, env_idx)
        self.placements = {"cereal_bowl_pos": src, "cereal_bowl_yaw": poses["cereal_bowl"][1],
                           "bowl_pos": poses["bowl"][0], "bowl_yaw": poses["bowl"][1], "spoon_pos": sp,
                           "spoon_yaw": sy, "cereal_seed": seeds}

    def _put(self, entity, p, yaw):
        b = len(p)
        entity.set_pose(Pose.create_from_pq(p=torch.as_tensor(p, dtype=torch.float32),
                                            q=yaw_quat(torch.as_tensor(yaw, dtype=torch.float32))))
        entity.set_linear_velocity(torch.zeros(b, 3))
        entity.set_angular_velocity(torch.zeros(b, 3))

    def layout(self, foot, seed: int = 0) -> np.ndarray:
        """[K, 3]: the cereal laid out in the cereal bowl standing with its axis's foot at ``foot``
        (world): layers from its floor up, each within the flared wall at its height
        (:func:`flared_layout`)."""
        return flared_layout(self.cereal.count, foot, self._floor["cereal_bowl"], self.source_radius,
                             self.source_height, float(self.cereal_spec.radius), seed)

    def _draw_physics(self, env_idx, rng) -> None:
        """The base's draws, then the cereal's friction and mass (x 0.8-1.2 each) per sub-scene."""
        super()._draw_physics(env_idx, rng)
        b = len(env_idx)
        fs = np.asarray(rng.uniform(0.8, 1.2, size=b)).reshape(b)
        ms = np.asarray(rng.uniform(0.8, 1.2, size=b)).reshape(b)
        for i, e in enumerate(torch.as_tensor(env_idx).tolist()):
            self.cereal.set_physics(e, float(fs[i]), float(ms[i]))
        self.world_params["physics"] |= {"cereal_friction_scale": fs.tolist(), "cereal_mass_scale": ms.tolist()}

    # ------------------------------------------------------------------ keypoints
    @classmethod
    def package_keypoints(cls, obj: str, pkg: dict) -> dict:
        """A spoon package without ``scoop`` (a reconstruction) gets it over its bowl's middle
        (:func:`spoon_bowl`), ``SPOON_TIP[1]`` over the bowl's bottom (the library's)."""
        if obj != "spoon" or "scoop" in pkg["keypoints"]:
            return {}
        (x, y, z), _, _ = spoon_bowl(pkg)
        return {"scoop": (pkg["links"][0]["name"], np.array([x, y, z + SPOON_TIP[1]]), np.array([0.0, 1.0, 0.0, 0.0]))}

    def derived_keypoint(self, obj: str, name: str):
        """``rest``: the spoon's grasp where the episode laid it (where place_spoon puts it back)."""
        if obj == "spoon" and name == "rest":
            _, gp, gq = self._package_keypoint("spoon", "grasp")
            kp = Pose.create_from_pq(p=torch.as_tensor(gp, dtype=torch.float32, device=self.device)[None],
                                     q=torch.as_tensor(gq, dtype=torch.float32, device=self.device)[None])
            pose = Pose.create(self.spoon_start) * kp
            return pose.p, pose.q
        raise KeyError(f"{ENV_ID}: no derived keypoint {name!r} of {obj!r}; valid: {self.DERIVED_KEYPOINTS.get(obj, ())}")

    # ------------------------------------------------------------------ state
    def spoon_from_start(self) -> torch.Tensor:
        return torch.linalg.norm(self.spoon.pose.p - self.spoon_start[:, :3], dim=-1)

    def spoon_put_back(self) -> torch.Tensor:
        """The judge's place_spoon: the spoon, once lifted ``LIFTED`` up in the episode, let go within
        ``PUT_BACK`` of where it lay, within ``PUT_BACK_TILT`` of flat, on the table (its frame's foot
        within 1 cm of the table top)."""
        self.lifted |= self.spoon.pose.p[:, 2] > LIFTED
        flat = upright(self.spoon.pose.q, PUT_BACK_TILT)
        on_table = self.spoon.pose.p[:, 2] < 0.01
        return self.lifted & ~self.grasped(self.spoon) & (self.spoon_from_start() <= PUT_BACK) & flat & on_table

    def get_state_dict(self):
        """The base's, plus where the spoon lay and whether it was lifted (place_spoon's judge)."""
        state = super().get_state_dict()
        state["task"]["spoon_start"] = self.spoon_start.clone()
        state["task"]["lifted"] = self.lifted[:, None].float()
        return state

    def set_state_dict(self, state: dict, env_idx: torch.Tensor = None):
        task = state.get("task") or {}
        extra = {k: task[k] for k in ("spoon_start", "lifted") if k in task}
        if extra:
            state = dict(state)
            state["task"] = {k: v for k, v in task.items() if k not in extra}
        super().set_state_dict(state, env_idx)
        for k, v in extra.items():
            t = torch.as_tensor(np.asarray(v), device=self.device)
            t = t[None] if t.ndim == 1 else t
            if k == "lifted":
                self.lifted = t.reshape(-1).bool()
            else:
                self.spoon_start = t.float()

    def tcp_to_spoon(self) -> torch.Tensor:
        return self._memoised("tcp_to_spoon", lambda: distance_to_points(
            self.agent.tcp_pose.p, self.spoon.pose.to_transformation_matrix(), self._spoon_surface)).clone()

    def spoon_grasped(self) -> torch.Tensor:
        """The judge's grasp_spoon: the spoon held, the TCP within ``GRASP_RADIUS`` of its grasp."""
        gp, _ = self.keypoint_pose("spoon", "grasp")
        near = torch.linalg.norm(self.agent.tcp_pose.p - gp, dim=-1) <= GRASP_RADIUS
        return near & self.grasped(self.spoon)

    def spoon_lifted(self) -> torch.Tensor:
        """[N] bool: the spoon's bowl over the cereal bowl's rim (out of the pile)."""
        sp, _ = self.keypoint_pose("spoon", "scoop")
        return sp[:, 2] > self.container_pose("cereal_bowl").p[:, 2] + self.source_height + 0.01

    def in_spoon(self) -> torch.Tensor:
        """[N, K] bool: the pieces in the spoon's bowl (its ellipse, from 2 mm under its bottom to
        its depth plus 2.5 radii over it: a heaped load counts)."""
        c, (a, b), depth = self.spoon_bowl
        r = float(self.cereal_spec.radius)
        return points_in_spoon(self.cereal.positions(), self.spoon.pose.p, self.spoon.pose.q, c, (a, b),
                               -0.002, depth + 2.5 * r)

    def cereal_counts(self) -> dict[str, torch.Tensor]:
        """{"in_spoon", "in_source", "in_target"}: [N] how many pieces lie in the spoon, in the
        cereal bowl (within its rim, from its foot to 1 cm over its rim) and in the target bowl."""
        return {k: v.clone() for k, v in self._memoised("cereal", self._cereal_masks).items() if k != "masks"}

    def _cereal_masks(self) -> dict:
        pts = self.cereal.positions()
        src, dst = self.container_pose("cereal_bowl"), self.container_pose("bowl")
        in_src = points_in_cylinder(pts, src.p, src.q, self.source_radius, 0.0, self.source_height + 0.01)
        in_dst = points_in_cylinder(pts, dst.p, dst.q, self.target_radius, 0.0, self.target_height + 0.01)
        in_sp = self.in_spoon()
        return {"in_spoon": count(in_sp), "in_source": count(in_src), "in_target": count(in_dst),
                "spilled": fraction(spilled(in_src, in_dst, in_sp))}

    def cereal_spilled(self) -> torch.Tensor:
        """[N] the share of the cereal in neither bowl nor the spoon (on the table, or below it)."""
        return self._memoised("cereal", self._cereal_masks)["spilled"].clone()

    # ------------------------------------------------------------------ task
    def _evaluate_task(self) -> dict[str, torch.Tensor]:
        c = self.cereal_counts()
        spill = self.cereal_spilled()
        held = self.grasped(self.spoon)
        put_back = self.spoon_put_back()  # every evaluation (it keeps whether the spoon was lifted)
        done = put_back if self.place_spoon else held
        success = (c["in_target"] >= IN_TARGET) & (spill <= MAX_SPILLED) & done
        return {"success": success, "in_spoon": c["in_spoon"], "in_source": c["in_source"],
                "in_target": c["in_target"], "cereal_spilled": spill, "spoon_held": held}

    def _task_obs(self) -> dict[str, torch.Tensor]:
        return dict(spoon_pose=self.spoon.pose.raw_pose, cereal_bowl_pose=self.source.pose.raw_pose,
                    bowl_pose=self.target.pose.raw_pose, in_target=self.cereal_counts()["in_target"][:, None].float())


def spoon_bowl(pkg: dict):
    """((x, y, z) of the bowl's middle on its bottom, (a, b) half-axes, depth) of a spoon package's
    bowl in its link frame: the library's ``spoon_bowl``, else (a reconstructed package) from its
    collision surface, the spoon lying along x with its bowl at +x (the library's pose): the middle
    of the lowest points' footprint on the +x half (the bowl's flat bottom), the half-length to the
    surface's +x end, the half-width across the middle half of it, the depth the highest point
    inside that ellipse."""
    if "spoon_bowl" in pkg:
        s = pkg["spoon_bowl"]
        return tuple(float(v) for v in s["center"]), tuple(float(v) for v in s["half_axes"]), float(s["depth"])
    pts = surface_points(pkg, n=8192).astype(float)
    mid = (pts[:, 0].min() + pts[:, 0].max()) / 2
    head = pts[pts[:, 0] > mid]
    z0 = head[:, 2].min()
    low = head[head[:, 2] <= z0 + 0.002]
    cx, cy = (low[:, 0].min() + low[:, 0].max()) / 2, (low[:, 1].min() + low[:, 1].max()) / 2
    a = float(head[:, 0].max() - cx)
    b = float(np.abs(head[np.abs(head[:, 0] - cx) < a / 2, 1] - cy).max())
    inside = ((head[:, 0] - cx) / a) ** 2 + ((head[:, 1] - cy) / b) ** 2 < 0.8
    return (float(cx), float(cy), float(z0)), (a, b), float(head[inside, 2].max() - z0)


def flared_layout(n: int, foot, floor: float, rim_radius: float, height: float, r: float, seed: int = 0) -> np.ndarray:
    """[n, 3] sphere centres (radius ``r``) filling a flared bowl standing with its axis's foot at
    ``foot`` (x, y, z world), its floor ``floor`` over the foot, its rim ``rim_radius`` wide at
    ``height``: square lattices of cell 2.25 r (``granular_positions``' spacing), layer over layer
    from the floor, each within the wall's inner radius at its height (the library bowls flare
    from half the rim's radius at the floor to the rim, 4 mm walls in 12 sides), less a margin (
    every centre jittered by up to 0.1 r; a wall sloping 45 degrees keeps a sphere's centre 1.4 r
    from it, hence the extra half radius of margin)."""
    foot = np.asarray(foot, dtype=float)
    cell, jit = 2.25 * r, 0.1 * r
    out, k = [], 0
    while len(out) < n:
        z = floor + r + jit + k * cell
        f = min(max((z - floor) / max(height - floor, 1e-6), 0.0), 1.0)
        inner = (0.5 + 0.5 * f) * rim_radius * math.cos(math.pi / 12) - 0.004 - 0.002 - 0.5 * r
        if inner < r + 2 * jit or z > height + 4 * r:
            raise ValueError(f"flared_layout: {n} spheres of radius {r} do not fit in the bowl "
                             f"({rim_radius} m rim, {height} m high): {len(out)} laid out")
        layer = granular_positions(400, foot[:2], inner, foot[2] + z - r - jit, r, seed=seed + k)
        layer = layer[np.abs(layer[:, 2] - (foot[2] + z)) <= 2 * jit + 1e-9]
        out.extend(layer[: n - len(out)].tolist())
        k += 1
    return np.asarray(out, dtype=float)

"""RoboSeek-PourMilk-v1 (Kinova Gen3): grasp the cup of milk, pour it into the bowl (the paper's
"Pour Milk": "pour milk into a bowl"; tasks.md, 4.3).

The milk is a :class:`~roboseek_ms.tasks.granular.GranularFill` of 100 droplets of 4 mm (27 mL),
laid out in the cup each episode. The pour is a tool step: the held cup's lip (measured in the
TCP frame once the grasp closed) is brought over the bowl, and the hand tilts the cup about it in
pieces, holds, and tilts it back (:func:`pour_motion`).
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
from roboseek_ms.tasks.scene import build_tabletop
from roboseek_ms.tasks.steps import TaskStep
from roboseek_ms.utils.geometry import axis_angle_to_quat, matrix_to_quat, quat_mul, quat_to_matrix, yaw_quat

ENV_ID = "RoboSeek-PourMilk-v1"
MILK = GranularSpec("milk", count=100, radius=0.004, mass=2.68e-4, friction=(0.2, 0.15), angular_damping=2.0)
"""100 droplets of 4 mm at 1000 kg/m3, slippery (tasks.md, 4.3: 27 mL; 200 would fill the cup 5 cm
deep). The angular damping stands in for a liquid's losses: at 0.5, a fifth of the droplets that
landed in the bowl rolled up its far wall and out (measured, seed 0)."""
SPEC = TaskSpec(ENV_ID, objects=("cup", "bowl"), robots=("kinova_gen3",), fills=("milk",))
CUP_AT, BOWL_AT = (0.475, -0.10), (0.55, 0.15)
"""m, the placements' centres (tasks.md, 4.3 puts them at x 0.45 and 0.50: a cup nearer than about
0.44 m left the level grasp's wrist at its limit, and the tilt's first piece swung the arm to
another branch, through the bowl; one further than 0.5 m slipped in the hand (seeds 5, 6 and 4);
with the bowl at x 0.5 the tilt folded the elbow to its limit (joint_4) and the arm swung
mid-pour (seeds 13-15). Measured with the scripted solution.)"""
PLACE_JITTER = (0.02, 0.03)  # m, uniform in x and in y about each centre
CUP_WALL, CUP_FLOOR = 0.004, 0.006  # m: the library cup's wall and bottom
GRASP_RADIUS = 0.015  # m: grasp_cup done when the cup is held with the TCP this close to its axis
IN_BOWL, MAX_SPILLED = 0.8, 0.1  # pour's and the task's thresholds (LTAMP's 10 % spilled)
UPRIGHT = math.radians(30)  # a cup let go counts as not dropped while this close to upright

GRASP_PITCH = 0.0
"""rad the cup grasp's approach is pitched down about the (level) closing axis."""
TABLE_Z = 0.0
"""The table's height, the robot's knowledge of its workspace (the cup stood on it when grasped)."""
POUR_ANGLE = math.radians(120)  # the tilt about the lip
POUR_PIECES = 8  # the tilt goes in this many pieces (each about 15 degrees)
POUR_HOLD = 20  # control steps (1 s) held tilted
LIP_IN = 0.045
"""m: the lip goes this far from the perceived ``inside`` point of the bowl toward the cup (about
40 % of the bowl's radius inside its rim: the stream leaves the lip moving away from the cup and
lands short of the middle; the task designer's plan, CEM refines the perceived point)."""
BOTTOM_ABOVE = 0.035
"""m: the upright cup's bottom this far above the perceived ``inside`` point before it tilts (the
library bowl's ``inside`` lies at 60 % of its 5-6 cm depth: the bottom clears the rim by 1 to 1.5
cm; 1.5 cm higher, 13 % of seed 0's droplets landed hard enough to leave the bowl)."""
LIFT = 0.07
"""m straight up with the cup before it is carried (the Gen3 holds a level hand only low: 10 cm up
seed 5's top was 8 mm out of reach, the reach search)."""
DESCEND = 0.04
"""m: the cup comes over the bowl this much higher than where it tilts, then down onto that, and
tilts back rising to it (a carry at the tilt's height, 1-1.5 cm over the rim, met the rim and
pushed the bowl 8 cm: seed 0; a cup that had slid 1.3 cm down in the hand while tilted came
back upright onto the rim and knocked the bowl over: seed 10)."""
NOMINAL_LIP = (0.036, 0.034)
"""m: where the lip is from the TCP when no tool point was measured, or the measured one lies
further than ``TOOL_REACH`` from the TCP: this far up and toward the bowl (the library cup held at
60 % of its height)."""
TOOL_REACH = 0.08
"""m: a measured tool point further than this from the TCP is not on what the hand holds (the
lip faces away from the task camera, and its pixel lifted with depth can land on the table behind
the cup: 11 cm off, seed 5)."""


def _unit_xy(v: torch.Tensor) -> torch.Tensor:
    v = v.clone()
    v[..., 2] = 0.0
    return v / torch.linalg.norm(v, dim=-1, keepdim=True).clamp(min=1e-9)


def lift_transition(previous, tcp_p, tcp_q, pos, quat, memory) -> list[Waypoint]:
    """pour's transition from the grasp: the cup lifted ``LIFT`` straight up, fingers closed,
    in pieces (off the table before it moves sideways toward the bowl)."""
    up = torch.zeros_like(tcp_p)
    up[:, 2] = LIFT
    return [Waypoint(tcp_p, tcp_q, CLOSED, hold=4), *line(tcp_p, tcp_p + up, tcp_q, CLOSED, 0.04, tol=0.015)]


def pour_geometry(pos: torch.Tensor, memory: dict):
    """(lip pivot [N, 3], TCP start [N, 3], hand quat [N, 4], tilt axis [N, 3]) of the pour for the
    perceived ``inside`` point ``pos`` of the bowl, from what the grasp did: its end TCP pose (the
    hand keeps that orientation while it carries the cup upright), the tool point it measured
    (else ``NOMINAL_LIP``) and the cup's grasp height over the table."""
    g = memory.get("grasp_cup")
    if g is None:
        raise KeyError("pour acts with the cup grasped by grasp_cup: no grasp_cup in the episode's memory")
    tcp0, q0 = g.tcp_pos.to(pos), g.tcp_quat.to(pos)
    d = _unit_xy(pos - tcp0)  # from the cup toward the bowl
    up = torch.zeros_like(pos)
    up[:, 2] = 1.0
    lip_rel = NOMINAL_LIP[0] * up + NOMINAL_LIP[1] * d
    if g.tool_offset is not None:  # measured, where it lies within a hand's reach of the TCP
        measured = (quat_to_matrix(q0) @ g.tool_offset.to(pos)[..., None])[..., 0]
        near = torch.linalg.norm(measured, dim=-1, keepdim=True) <= TOOL_REACH
        lip_rel = torch.where(near, measured, lip_rel)
    grasp_height = tcp0[:, 2:] - TABLE_Z  # the TCP over the cup's bottom
    start = pos - LIP_IN * d - lip_rel
    start[:, 2:] = pos[:, 2:] + BOTTOM_ABOVE + grasp_height
    pivot = start + lip_rel
    axis = torch.cross(up, d, dim=-1)  # a turn about up x d tips the cup's opening toward the bowl
    return pivot, start, q0, axis


def tilted(pivot, start, q0, axis, angle: float):
    """The TCP pose with the held cup turned ``angle`` rad about the lip pivot."""
    r = axis_angle_to_quat(axis, torch.full((len(pivot),), float(angle), dtype=pivot.dtype))
    R = quat_to_matrix(r)
    return pivot + (R @ (start - pivot)[..., None])[..., 0], quat_mul(r, q0)


def pour_motion(pos: torch.Tensor, quat: torch.Tensor, memory: dict) -> list[Waypoint]:
    """pour's waypoints for the perceived ``inside`` point of the bowl (:func:`pour_geometry`): the
    cup carried upright over the bowl's near half (``DESCEND`` higher, then down), tilted
    ``POUR_ANGLE`` about its lip in ``POUR_PIECES`` pieces, held ``POUR_HOLD`` steps, tilted back
    the same way while it rises ``DESCEND``."""
    pivot, start, q0, axis = pour_geometry(pos, memory)
    above = start.clone()
    above[:, 2] += DESCEND
    w = [Waypoint(above, q0, CLOSED, 0.015, 60), Waypoint(start, q0, CLOSED, 0.01, 30)]
    for i in range(1, POUR_PIECES + 1):
        p, q = tilted(pivot, start, q0, axis, POUR_ANGLE * i / POUR_PIECES)
        w.append(Waypoint(p, q, CLOSED, 0.015, 12, rot_tol=0.1))
    w.append(Waypoint(p, q, CLOSED, hold=POUR_HOLD))
    lift = torch.zeros_like(pivot)
    for i in range(POUR_PIECES - 1, -1, -1):  # back, rising to where it came from (over the rim)
        lift[:, 2] = DESCEND * (1 - i / POUR_PIECES)
        p, q = tilted(pivot + lift, start + lift, q0, axis, POUR_ANGLE * i / POUR_PIECES)
        w.append(Waypoint(p, q, CLOSED, 0.015, 12, rot_tol=0.1))
    return w + [Waypoint(above, q0, CLOSED, hold=6)]


# ------------------------------------------------------------------ reward state
REWARD_STATE = (
    Quantity("grasped", "[N]", "bool", "the gripper holds the cup", read=lambda e, _: e.grasped(e.cup)),
    Quantity("tcp_to_surface", "[N]", "m", "from the TCP (between the fingertips) to the nearest point of the "
             "cup's surface", read=lambda e, _: e.tcp_to_cup()),
    Quantity("milk_in_bowl", "[N]", "fraction", "the share of the milk's droplets inside the bowl",
             read=lambda e, _: e.milk_fractions()["in_bowl"]),
    Quantity("milk_in_cup", "[N]", "fraction", "the share of the milk's droplets still inside the cup",
             read=lambda e, _: e.milk_fractions()["in_cup"]),
    Quantity("milk_spilled", "[N]", "fraction", "the share of the droplets in neither the cup nor the bowl",
             read=lambda e, _: e.milk_fractions()["spilled"]),
    Quantity("cup_tilt", "[N]", "rad", "the cup's axis from the vertical (0: upright)",
             read=lambda e, _: e.cup_tilt()),
    TCP_POS,
)
"""What a reward of Pour Milk may read (:mod:`roboseek_ms.rewardgen.runtime`)."""


@state_reward(REWARD_STATE)
def reward_grasp_cup(s):
    """Held, plus a kernel of the fingers' distance to the cup."""
    return s.grasped.float() + 0.5 * (1 - torch.tanh(s.tcp_to_surface / 0.05))


@state_reward(REWARD_STATE)
def reward_pour(s):
    """The share of the milk in the bowl less the share spilled."""
    return s.milk_in_bowl - s.milk_spilled


@register_env(ENV_ID, max_episode_steps=800)
class PourMilkEnv(RoboSeekTaskEnv):
    """
    **Task description:** the Kinova Gen3 grasps the cup of milk from its side and pours the milk
    into the bowl beside it.

    **Steps** (``task_steps``, in order): ``grasp_cup`` (perceived: the cup's ``side_grasp``, the
    approach level from the robot's base, the fingers closing across the cup), ``pour`` (perceived:
    the bowl's ``inside``; a tool step: the cup's ``lip``, measured in the hand once the grasp
    closed, goes ``LIP_IN`` from the bowl's middle toward the cup, the cup's bottom ``BOTTOM_ABOVE``
    over it, and the cup tilts ``POUR_ANGLE`` about the lip in pieces, holds, and tilts back).

    **Randomizations:** the cup's and the bowl's x/y (``PLACE_JITTER`` about ``CUP_AT`` and
    ``BOWL_AT``) and yaw, the milk's layout in the cup, the robot's rest pose plus small joint
    noise. Proxy-real also draws the objects' and the robot's physics per episode, and the milk's
    friction and mass (x 0.8-1.2 each).

    **Success conditions:** at least ``IN_BOWL`` of the droplets in the bowl, at most
    ``MAX_SPILLED`` in neither the cup nor the bowl, the cup not dropped (held, or standing upright).

    **Observations:** agent state, ``tcp_pose``, ``step_index`` and the ground-truth ``cup_pose``,
    ``bowl_pose`` and ``milk_in_bowl`` (for training and tests; a method in proxy-real sees none).
    """

    SPEC = SPEC
    REWARD_STATE = REWARD_STATE
    SUPPORTED_ROBOTS = list(SPEC.robots)
    TASK_CAMERA = ([0.05, -0.45, 0.8], [0.48, 0.03, 0.05])
    RENDER_CAMERA = ([0.1, -0.95, 0.7], [0.5, 0.03, 0.08])
    DERIVED_KEYPOINTS = {"cup": ("side_grasp", "lip"), "bowl": ()}
    KEYPOINT_ALIASES = {"cup": {"grasp": ("grasp", "center"), "side_grasp": ("grasp", "center"), "lip": ("rim", "top")},
                        "bowl": {"inside": ("inside", "center")}}
    """A reconstructed package has ``top`` and ``center`` only: a method that registers one reads the
    grasp at its ``center`` and the tool point at its ``top`` (the opening's middle: the pour then
    turns about a point a radius short of the lip)."""

    def __init__(self, *args, robot_uids: str = "kinova_gen3", placement_jitter: tuple = PLACE_JITTER,
                 milk: GranularSpec = MILK, **kwargs):
        jit = tuple(float(x) for x in np.broadcast_to(np.asarray(placement_jitter, dtype=float), (2,)))
        if not all(0.0 <= x <= 0.05 for x in jit):
            raise ValueError(f"{ENV_ID}: placement_jitter must be (x, y) in [0, 0.05] m, got {placement_jitter!r}")
        self.placement_jitter = jit
        self.milk_spec = milk
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    def _make_steps(self) -> tuple[TaskStep, ...]:
        return (
            TaskStep("grasp_cup", "cup", "side_grasp", "open_then_close", orient="side", tilt=GRASP_PITCH,
                     reward=reward_grasp_cup,
                     success=lambda e: e.cup_grasped(), budget=170,
                     doc="the fingers closed across the cup, holding it"),
            TaskStep("pour", "bowl", "inside", "closed", tool=("cup", "lip"), motion=pour_motion,
                     transition=lift_transition, reward=reward_pour, budget=260,
                     success=lambda e: (e.milk_fractions()["in_bowl"] >= IN_BOWL)
                     & (e.milk_fractions()["spilled"] <= MAX_SPILLED),
                     doc=f"at least {IN_BOWL:.0%} of the milk in the bowl, at most {MAX_SPILLED:.0%} spilled"),
        )

    # ------------------------------------------------------------------ scene
    def _load_task_scene(self, options: dict):
        build_tabletop(self.scene)
        self.cup = build_asset(self.scene, self.package_dirs["cup"], name="cup",
                               initial_pose=sapien.Pose([*CUP_AT, 0.001]))
        self.bowl = build_asset(self.scene, self.package_dirs["bowl"], name="bowl",
                                initial_pose=sapien.Pose([*BOWL_AT, 0.001]))
        self.objects = {"cup": self.cup, "bowl": self.bowl}
        self.milk = GranularFill(self.scene, self.milk_spec)
        self._axis = {}
        self.cup_radius, self.cup_height = self._container("cup")
        self.bowl_radius, self.bowl_height = self._container("bowl")
        self._cup_surface = torch.as_tensor(surface_points(self.packages["cup"]), device=self.device)

    def _container(self, obj: str) -> tuple[float, float]:
        """(radius, height) m of an upright container, and its axis's foot in its link frame
        (``_axis[obj]``): the library's ``rim`` keypoint (the axis the frame's z, the bottom at 0),
        else (a reconstructed package: ``top`` and ``center`` only) its collision surface's extent
        about the middle of its footprint."""
        kps = self.packages[obj]["keypoints"]
        if "rim" in kps:
            x, y, z = kps["rim"]["position"]
            self._axis[obj] = (0.0, 0.0, 0.0)
            return float(math.hypot(x, y)), float(z)
        pts = surface_points(self.packages[obj]).astype(float)
        lo, hi = pts.min(0), pts.max(0)
        c = (lo + hi) / 2
        self._axis[obj] = (float(c[0]), float(c[1]), float(lo[2]))
        return float(np.linalg.norm(pts[:, :2] - c[:2], axis=1).max()), float(hi[2] - lo[2])

    def container_pose(self, obj: str) -> Pose:
        """The world pose of the foot of ``obj``'s axis (z up the container's axis)."""
        entity = self.objects[obj]
        off = torch.tensor([self._axis[obj]], dtype=torch.float32, device=self.device).expand(self.num_envs, 3)
        return entity.pose * Pose.create_from_pq(p=off)

    def _place(self, env_idx: torch.Tensor, rng) -> None:
        b = len(env_idx)
        jx, jy = self.placement_jitter
        f32 = dict(dtype=torch.float32)
        poses = {}
        for name, entity, at in (("cup", self.cup, CUP_AT), ("bowl", self.bowl, BOWL_AT)):
            # the axis's foot at the drawn point on the table (the library's frames have it at 0)
            ax, ay, az = self._axis[name]
            p = np.stack([at[0] + rng.uniform(-jx, jx), at[1] + rng.uniform(-jy, jy), np.full(b, 0.001)], -1)
            yaw = np.asarray(rng.uniform(-math.pi, math.pi)).reshape(b)
            c, s = np.cos(yaw), np.sin(yaw)
            origin = p - np.stack([c * ax - s * ay, s * ax + c * ay, np.full(b, az)], -1)
            entity.set_pose(Pose.create_from_pq(p=torch.as_tensor(origin, **f32), q=yaw_quat(torch.as_tensor(yaw, **f32))))
            entity.set_linear_velocity(torch.zeros(b, 3))
            entity.set_angular_velocity(torch.zeros(b, 3))
            poses[name] = (p, yaw)
        seeds = np.asarray(rng.randint(0, 2 ** 31 - 1)).reshape(b)
        cup_p = poses["cup"][0]
        pos = np.stack([self.milk.layout(cup_p[i, :2], self.cup_radius - CUP_WALL, cup_p[i, 2] + CUP_FLOOR,
                                         seed=int(seeds[i])) for i in range(b)])
        self.milk.set_positions(pos, env_idx)
        self.placements = {"cup_pos": cup_p, "cup_yaw": poses["cup"][1], "bowl_pos": poses["bowl"][0],
                           "bowl_yaw": poses["bowl"][1], "milk_seed": seeds}

    def _draw_physics(self, env_idx, rng) -> None:
        """The base's draws, then the milk's friction and mass (x 0.8-1.2 each) per sub-scene."""
        super()._draw_physics(env_idx, rng)
        b = len(env_idx)
        fs = np.asarray(rng.uniform(0.8, 1.2, size=b)).reshape(b)
        ms = np.asarray(rng.uniform(0.8, 1.2, size=b)).reshape(b)
        for i, e in enumerate(torch.as_tensor(env_idx).tolist()):
            self.milk.set_physics(e, float(fs[i]), float(ms[i]))
        self.world_params["physics"] |= {"milk_friction_scale": fs.tolist(), "milk_mass_scale": ms.tolist()}

    # ------------------------------------------------------------------ keypoints
    def derived_keypoint(self, obj: str, name: str):
        """``side_grasp``: the cup's ``grasp`` point, the approach level from the robot's base toward
        it, the fingers closing level across (the perception rule ``side``); ``lip``: the cup's rim
        point on the side facing the bowl (the tool point the pour turns about)."""
        cup = self.container_pose("cup")
        if obj == "cup" and name == "side_grasp":
            _, gp, _ = self._package_keypoint("cup", "grasp")
            p = (self.cup.pose * Pose.create_from_pq(p=torch.as_tensor(gp, dtype=torch.float32, device=self.device)[None])).p
            z = _unit_xy(p - self.agent.robot.pose.p.to(p))
            x = torch.zeros_like(z)
            x[:, 2] = -1.0
            y = torch.cross(z, x, dim=-1)
            c, s = math.cos(GRASP_PITCH), math.sin(GRASP_PITCH)
            return p, matrix_to_quat(torch.stack([c * x - s * z, y, s * x + c * z], -1))
        if obj == "cup" and name == "lip":
            R = quat_to_matrix(cup.q)
            d_world = _unit_xy(self.container_pose("bowl").p - cup.p)
            d = (R.transpose(-1, -2) @ d_world[..., None])[..., 0]  # in the cup's frame, onto its rim's plane
            d[:, 2] = 0.0
            d = d / torch.linalg.norm(d, dim=-1, keepdim=True).clamp(min=1e-9)
            local = d * self.cup_radius
            local[:, 2] = self.cup_height
            return cup.p + (R @ local[..., None])[..., 0], cup.q
        raise KeyError(f"{ENV_ID}: no derived keypoint {name!r} of {obj!r}; valid: {self.DERIVED_KEYPOINTS.get(obj, ())}")

    # ------------------------------------------------------------------ state
    def tcp_to_cup(self) -> torch.Tensor:
        return self._memoised("tcp_to_cup", lambda: distance_to_points(
            self.agent.tcp_pose.p, self.cup.pose.to_transformation_matrix(), self._cup_surface)).clone()

    def cup_tilt(self) -> torch.Tensor:
        return tilt(self.cup.pose.q)

    def cup_grasped(self) -> torch.Tensor:
        """The judge's grasp_cup: the cup held, the TCP within ``GRASP_RADIUS`` of its axis."""
        cup = self.container_pose("cup")
        axis = quat_to_matrix(cup.q)[:, :, 2]
        d = self.agent.tcp_pose.p - cup.p
        off = torch.linalg.norm(d - (d * axis).sum(-1, keepdim=True) * axis, dim=-1)
        return (off <= GRASP_RADIUS) & self.grasped(self.cup)

    def milk_fractions(self) -> dict[str, torch.Tensor]:
        """{"in_bowl", "in_cup", "spilled"}: [N] shares of the droplets inside the bowl (within its
        rim's radius, from its bottom to 1 cm over its rim), inside the cup (within its inner
        radius, from its floor to its rim) and in neither."""
        def f():
            pts = self.milk.positions()
            bowl, cup = self.container_pose("bowl"), self.container_pose("cup")
            in_bowl = points_in_cylinder(pts, bowl.p, bowl.q, self.bowl_radius, 0.0, self.bowl_height + 0.01)
            in_cup = points_in_cylinder(pts, cup.p, cup.q, self.cup_radius - CUP_WALL + 1e-3, 0.0, self.cup_height)
            return {"in_bowl": fraction(in_bowl), "in_cup": fraction(in_cup & ~in_bowl),
                    "spilled": fraction(spilled(in_bowl, in_cup))}

        return {k: v.clone() for k, v in self._memoised("milk", f).items()}

    # ------------------------------------------------------------------ task
    def _evaluate_task(self) -> dict[str, torch.Tensor]:
        m = self.milk_fractions()
        held = self.grasped(self.cup)
        not_dropped = held | upright(self.cup.pose.q, UPRIGHT)
        success = (m["in_bowl"] >= IN_BOWL) & (m["spilled"] <= MAX_SPILLED) & not_dropped
        return {"success": success, "milk_in_bowl": m["in_bowl"], "milk_in_cup": m["in_cup"],
                "milk_spilled": m["spilled"], "cup_held": held, "cup_not_dropped": not_dropped}

    def _task_obs(self) -> dict[str, torch.Tensor]:
        return dict(cup_pose=self.cup.pose.raw_pose, bowl_pose=self.bowl.pose.raw_pose,
                    milk_in_bowl=self.milk_fractions()["in_bowl"][:, None])

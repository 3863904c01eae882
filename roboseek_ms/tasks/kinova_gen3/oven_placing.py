"""RoboSeek-OvenPlacing-v1 (Kinova Gen3): open the toaster oven's bottom-hinged door, place the
bread inside (the paper's "Oven Placing": "open the oven, place a bread into it")."""

from __future__ import annotations

import numpy as np
import sapien
import torch
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.pose import Pose

from roboseek_ms.rewardgen.runtime import Quantity, state_reward
from roboseek_ms.tasks.assets import build_asset
from roboseek_ms.tasks.base import RoboSeekTaskEnv, TaskSpec
from roboseek_ms.tasks.motion import CLOSED, GRIP_STEPS, OPEN, Waypoint, arc, line
from roboseek_ms.tasks.objects import DoorModel, DoorTask, surface_points
from roboseek_ms.tasks.rewards import TCP_POS, distance_to_box, distance_to_points
from roboseek_ms.tasks.scene import build_tabletop
from roboseek_ms.tasks.steps import TaskStep
from roboseek_ms.utils.geometry import axis_angle_to_quat, matrix_to_quat, quat_mul, quat_to_matrix, yaw_quat

ENV_ID = "RoboSeek-OvenPlacing-v1"
OPEN_TARGET = 0.40  # rad: open_door pulls the door along its arc this far; gravity takes it on
SPEC = TaskSpec(ENV_ID, objects=("oven", "bread"), robots=("kinova_gen3",),
                capture={"oven": {"qpos": {"door_joint": 1.2}, "template": "door_bottom"}})
HANDLE_PITCH = 0.52
"""rad the handle grasp's approach is pitched down from the horizontal, about the bar (tasks.md,
4.1: the Gen3 holds the handle over the door's arc from a front at 0.55 m only pitched 20 to 40
degrees down)."""
NOMINAL_HINGE = (0.03, 0.20)
"""m: where the task designer's plan puts the hinge from the handle: this far behind the bar
(the handle's standoff) and below it (the library oven's, measured once); open_door's nominal
offset is the handle grasp carried about it by ``OPEN_TARGET``. CEM refines it."""
DOOR_OPEN = 1.2  # rad (69 degrees): the door counts as open at this angle (its stop at pi/2)
OPEN_ENOUGH = 0.2  # rad: open_door has done its part when the door is past this (it falls on)
INSIDE_MARGIN = 0.01  # m inside the cavity's walls
PLACE_FROM_INSIDE = (0.083, 0.083)
"""m: the release point from the oven's perceived ``inside`` keypoint (the cavity's middle, 3 cm
over its floor): this far back toward the robot, level, and up, the task designer's plan (on the
library oven: 10 cm behind the front face, the bread's middle bottom ``BREAD_ABOVE`` over the
floor). CEM refines the perceived point by its residual."""
PLACE_PITCH = 1.0
"""rad the release's approach leans from straight down into the oven (the reach search: at 0.6
the wrist met the oven's top board)"""
PLACE_BACK = 0.20  # m back along the release's approach where the line in starts: out of the mouth
BREAD_ABOVE = 0.05  # m the bread's middle bottom clears the cavity floor when let go (it hangs tilted)
PLACE_DOWN = (0.0, 1.0, 0.0, 0.0)  # wxyz: pointing down, the TCP's x along the world's xIDENTITY = (1.0, 0.0, 0.0, 0.0)


def nominal_open_offset(angle: float = OPEN_TARGET, pitch: float = HANDLE_PITCH,
                        hinge=NOMINAL_HINGE) -> tuple[tuple, tuple]:
    """open_door's nominal ((x, y, z), (w, x, y, z)) in the handle grasp's TCP frame: the grasp
    turned ``angle`` about a hinge ``hinge`` (behind, below) from the bar, along the bar (the TCP's
    x), the door's top coming toward the robot. Worked in a frame where the closed door faces -x."""
    q0 = torch.tensor([[0.5, 0.5, 0.5, 0.5]], dtype=torch.float64)  # approach +x, y up, x along +y
    q0 = quat_mul(q0, axis_angle_to_quat(torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64),
                                         torch.tensor([pitch], dtype=torch.float64)))
    c = torch.tensor([hinge[0], 0.0, -hinge[1]], dtype=torch.float64)
    r = axis_angle_to_quat(torch.tensor([[0.0, -1.0, 0.0]], dtype=torch.float64), torch.tensor([angle], dtype=torch.float64))
    R, R0 = quat_to_matrix(r)[0], quat_to_matrix(q0)[0]
    p1 = c + R @ (-c)
    pos = R0.T @ p1
    q = matrix_to_quat((R0.T @ R @ R0)[None])[0]
    return tuple(float(x) for x in pos), tuple(float(x) for x in q)


def door_arc_motion(pos: torch.Tensor, quat: torch.Tensor, memory: dict) -> list[Waypoint]:
    """open_door's waypoints: from where the handle grasp ended along the arc that carries that
    pose to the keypoint (a door about its hinge), in pieces, fingers closed, then a moment more."""
    if "grasp_handle" not in memory:
        return [Waypoint(pos, quat, CLOSED, 0.01, 60), Waypoint(pos, quat, CLOSED, hold=6)]
    g = memory["grasp_handle"]
    w = arc(g.tcp_pos.to(pos), g.tcp_quat.to(pos), pos, quat, CLOSED, tol=0.012, max_steps=25)
    return [*w[:-1], Waypoint(pos, quat, CLOSED, 0.008, 50), Waypoint(pos, quat, CLOSED, hold=4)]


def let_go_transition(previous, tcp_p, tcp_q, pos, quat, memory) -> list[Waypoint]:
    """grasp_bread's transition from the door's handle: let go, up (the fingers slide off the bar
    along their closing axis, above it while the door falls away toward the robot and down),
    then back and up, clear of the falling door's sweep."""
    up = torch.zeros_like(tcp_p)
    up[:, 2] = 1.0
    w = [Waypoint(tcp_p, tcp_q, OPEN, hold=GRIP_STEPS // 2 + 2)]
    w += [Waypoint(tcp_p + 0.03 * up, tcp_q, OPEN, 0.015, 15)]
    back = -quat_to_matrix(tcp_q)[:, :, 2]
    back[:, 2] = 0.0
    back = back / torch.linalg.norm(back, dim=-1, keepdim=True).clamp(min=1e-9)
    w += [Waypoint(tcp_p + 0.12 * up + 0.08 * back, tcp_q, OPEN, 0.02, 40)]
    return w


def release_pose(pos: torch.Tensor, quat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The release pose from the perceived ``inside`` point ``pos`` [N, 3] (its orientation is not
    used): ``PLACE_FROM_INSIDE`` back toward the robot's base and up; pointing down, the bread's
    length (the TCP's x) along the line from the base, the fingers closing level across it,
    leaning ``PLACE_PITCH`` into the oven about the closing axis (turned a quarter, the bread
    across the mouth, the upper finger met the top board: measured)."""
    d = pos.clone()
    d[:, 2] = 0.0
    d = d / torch.linalg.norm(d, dim=-1, keepdim=True).clamp(min=1e-9)
    back, up = PLACE_FROM_INSIDE
    at = pos - back * d
    at[:, 2] += up
    yaw = torch.atan2(d[:, 1], d[:, 0])
    lean = axis_angle_to_quat(torch.tensor([[0.0, 1.0, 0.0]], dtype=pos.dtype), torch.tensor([PLACE_PITCH], dtype=pos.dtype))
    down = torch.tensor([PLACE_DOWN], dtype=pos.dtype)
    return at, quat_mul(yaw_quat(yaw), quat_mul(down, lean).expand(len(pos), 4))


def place_motion(pos: torch.Tensor, quat: torch.Tensor, memory: dict) -> list[Waypoint]:
    """place_bread's waypoints for the perceived ``inside`` point: to :func:`release_pose` from
    ``PLACE_BACK`` out along its approach (in front of the mouth, over the open door, the hand
    above the oven's top: 10 cm out the gripper met the top board's edge, measured), in along the
    approach, let go, back out 6 cm (the fingers off the bread) and wait while it settles."""
    pos, quat = release_pose(pos, quat)
    a = quat_to_matrix(quat)[:, :, 2]
    start = pos - PLACE_BACK * a
    return [Waypoint(start, quat, CLOSED, 0.02, 60), *line(start, pos, quat, CLOSED, 0.03, tol=0.01, max_steps=25),
            Waypoint(pos, quat, CLOSED, 0.008, 30), Waypoint(pos, quat, OPEN, hold=2 * GRIP_STEPS),
            Waypoint(pos - 0.06 * a, quat, OPEN, 0.02, 30), Waypoint(pos - 0.06 * a, quat, OPEN, hold=8)]


def oven_size(pkg: dict, door: DoorModel) -> tuple[float, float, float]:
    """(D, W, H) m of the oven's carcass: the library's own ``size``, or a reconstruction's
    carcass (the door's parent link) bounding box, its height over the table."""
    if "size" in pkg:
        return tuple(float(x) for x in pkg["size"])
    pts = surface_points(pkg, door.parent_name)
    lo, hi = pts.min(0), pts.max(0)
    return float(hi[0] - lo[0]), float(hi[1] - lo[1]), float(hi[2])


def _part(e, which: str):
    return e.door_link if which == "door" else e.bread


PARTS = ("door", "bread")
REWARD_STATE = (
    Quantity("door_angle", "[N]", "rad", "how far the oven's door is turned open about its hinge (0: shut)",
             read=lambda e, _: e.door_angle),
    Quantity("grasped", "[N]", "bool", "the gripper holds the part (the door, or the bread)", PARTS,
             read=lambda e, a: e.grasped(_part(e, a))),
    Quantity("tcp_to_surface", "[N]", "m", "from the TCP (between the fingertips) to the nearest point of the "
             "part's surface", PARTS, read=lambda e, a: e.tcp_to_surface(a)),
    Quantity("bread_in_oven", "[N]", "bool", "the bread's centre inside the oven's cavity",
             read=lambda e, _: e.bread_in_oven),
    Quantity("bread_to_cavity", "[N]", "m", "from the bread's centre to the oven's cavity box (0 inside)",
             read=lambda e, _: e.bread_to_cavity()),
    TCP_POS,
    Quantity("part_pos", "[N, 3]", "m", "the part's origin in the world frame", PARTS,
             read=lambda e, a: _part(e, a).pose.p),
)
"""What a reward of Oven Placing may read (:mod:`roboseek_ms.rewardgen.runtime`)."""


@state_reward(REWARD_STATE)
def reward_grasp_handle(s):
    """Held, plus a kernel of the fingers' distance to the door."""
    return s.grasped("door").float() + 0.5 * (1 - torch.tanh(s.tcp_to_surface("door") / 0.05))


@state_reward(REWARD_STATE)
def reward_open_door(s):
    """The door's angle (rad)."""
    return s.door_angle


@state_reward(REWARD_STATE)
def reward_grasp_bread(s):
    """Held, plus a kernel of the fingers' distance to the bread."""
    return s.grasped("bread").float() + 0.5 * (1 - torch.tanh(s.tcp_to_surface("bread") / 0.05))


@state_reward(REWARD_STATE)
def reward_place_bread(s):
    """In the oven and let go, less the distance to the cavity."""
    return (s.bread_in_oven & ~s.grasped("bread")).float() - s.bread_to_cavity


@register_env(ENV_ID, max_episode_steps=1000)
class OvenPlacingEnv(DoorTask, RoboSeekTaskEnv):
    """
    **Task description:** the Kinova Gen3 opens the toaster oven's bottom-hinged door by its
    handle and places the bread from the table inside it.

    **Steps** (``task_steps``, in order): ``grasp_handle`` (perceived: the door's handle, the
    approach pitched ``HANDLE_PITCH`` down, fingers closing across the bar), ``open_door``
    (derived: the grasp carried along the door's arc by ``OPEN_TARGET``, in the handle grasp's
    frame; the door's weight takes it on to its stop once let go), ``grasp_bread`` (perceived: the
    bread, from above, across its width), ``place_bread`` (perceived: the oven's ``inside``; let go
    ``PLACE_FROM_INSIDE`` from it toward the mouth, leaning ``PLACE_PITCH`` into the oven).

    **Randomizations:** the oven's x/y/yaw (its front face ``front_x`` in front of the base), the
    bread's x/y/yaw on the table beside it, the robot's rest pose plus small joint noise.
    Proxy-real also draws the objects' and the robot's physics per episode (the door's damping and
    friction, the bread's mass and friction).

    **Success conditions:** the door open (at least ``DOOR_OPEN``), the bread's centre inside the
    oven's cavity, released.

    **Observations:** agent state, ``tcp_pose``, ``step_index`` and the ground-truth
    ``door_angle``, ``bread_pose``, ``handle_pose`` (for training and tests; a method in proxy-real
    sees none of them).
    """

    DOOR_ASSET = "oven"

    SPEC = SPEC
    REWARD_STATE = REWARD_STATE
    SUPPORTED_ROBOTS = list(SPEC.robots)
    TASK_CAMERA = ([0.05, -0.5, 0.75], [0.5, -0.12, 0.1])
    RENDER_CAMERA = ([0.1, -1.05, 0.8], [0.55, -0.05, 0.12])
    KEYPOINT_ALIASES = {"oven": {"handle": ("handle", "moving_front")}, "bread": {"grasp": ("grasp", "top")}}
    DERIVED_KEYPOINTS = {"oven": ("handle_open",), "bread": ()}

    def __init__(self, *args, robot_uids: str = "kinova_gen3", front_x: float = 0.62,
                 placement_jitter: tuple = (0.015, 0.03, 0.08), **kwargs):
        self.placement_jitter = tuple(map(float, placement_jitter))
        self.front_x = float(front_x)
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    def _make_steps(self) -> tuple[TaskStep, ...]:
        self.door_model = DoorModel(self.packages["oven"])
        return (
            TaskStep("grasp_handle", "oven", "handle", "open_then_close", orient="front", tilt=HANDLE_PITCH,
                     reward=reward_grasp_handle, success=lambda e: e.handle_grasped(), budget=170,
                     doc="the fingers closed on the door's handle, holding the door"),
            TaskStep("open_door", "oven", "handle_open", "closed", frame="grasp_handle",
                     offset=nominal_open_offset(), reward=reward_open_door,
                     success=lambda e: e.door_angle >= OPEN_ENOUGH, budget=120, motion=door_arc_motion,
                     doc=f"the door pulled past {OPEN_ENOUGH} rad along its arc (its weight takes it on)"),
            TaskStep("grasp_bread", "bread", "grasp", "open_then_close", orient="top_down_across",
                     reward=reward_grasp_bread, success=lambda e: e.grasped(e.bread), budget=170,
                     transition=let_go_transition, doc="the bread held in the gripper"),
            TaskStep("place_bread", "oven", "inside", "release", reward=reward_place_bread,
                     success=lambda e: e.bread_in_oven & ~e.grasped(e.bread), budget=300, motion=place_motion,
                     doc="the bread let go inside the oven's cavity"),
        )

    # ------------------------------------------------------------------ scene
    def _load_task_scene(self, options: dict):
        build_tabletop(self.scene)
        self.oven = build_asset(self.scene, self.package_dirs["oven"], name="oven", initial_pose=sapien.Pose([0.75, 0.0, 0.0]))
        self.bread = build_asset(self.scene, self.package_dirs["bread"], name="bread",
                                 initial_pose=sapien.Pose([0.45, -0.3, 0.002]))
        self.objects = {"oven": self.oven, "bread": self.bread}
        dm = self.door_model
        self.door_link = self.oven.links_map[dm.link_name]
        self._door_qidx = self.oven.active_joints_map[dm.joint_name].active_index[0]
        self._surface = {"door": torch.as_tensor(surface_points(self.packages["oven"], dm.link_name), device=self.device),
                         "bread": torch.as_tensor(surface_points(self.packages["bread"]), device=self.device)}
        D, W, H = self.oven_size = oven_size(self.packages["oven"], self.door_model)
        self._cavity = self._cavity_box(D, W, H)

    def _cavity_box(self, D, W, H):
        """(lo, hi) of the cavity in the carcass frame: from the front face to the back board, between
        the side boards, floor to ceiling (the library oven: 3 cm feet, 1 cm boards), less a margin."""
        t, foot = 0.01, 0.03
        m = INSIDE_MARGIN
        lo = torch.tensor([-D / 2 + m, -W / 2 + t + m, foot + t], dtype=torch.float32, device=self.device)
        hi = torch.tensor([D / 2 - t - m, W / 2 - t - m, H - t - m], dtype=torch.float32, device=self.device)
        return lo, hi

    def _place(self, env_idx: torch.Tensor, rng) -> None:
        b = len(env_idx)
        jx, jy, jyaw = self.placement_jitter
        D = float(self.oven_size[0])
        f32 = dict(dtype=torch.float32)
        oven = np.stack([self.front_x + D / 2 + rng.uniform(-jx, jx), rng.uniform(-jy, jy), np.zeros(b)], -1)
        oven_yaw = np.asarray(rng.uniform(-jyaw, jyaw)).reshape(b)
        self.oven.set_pose(Pose.create_from_pq(p=torch.as_tensor(oven, **f32), q=yaw_quat(torch.as_tensor(oven_yaw, **f32))))
        self.oven.set_qpos(torch.zeros(b, self.oven.max_dof))
        self.oven.set_qvel(torch.zeros(b, self.oven.max_dof))
        bread = np.stack([0.45 + rng.uniform(-0.03, 0.03), -0.30 + rng.uniform(-0.03, 0.03), np.full(b, 0.002)], -1)
        bread_yaw = np.asarray(rng.uniform(-0.24, 0.24)).reshape(b)
        self.bread.set_pose(Pose.create_from_pq(p=torch.as_tensor(bread, **f32), q=yaw_quat(torch.as_tensor(bread_yaw, **f32))))
        self.bread.set_linear_velocity(torch.zeros(b, 3))
        self.bread.set_angular_velocity(torch.zeros(b, 3))
        self.placements = {"oven_pos": oven, "oven_yaw": oven_yaw, "bread_pos": bread, "bread_yaw": bread_yaw}

    # ------------------------------------------------------------------ keypoints
    def _model_keypoints(self, obj: str) -> dict:
        """The door's handle with the approach pitched ``HANDLE_PITCH`` down (about the bar, the TCP's x)."""
        if obj != "oven":
            return {}
        kps = dict(self.door_model.keypoints)
        t = axis_angle_to_quat(torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64), torch.tensor([HANDLE_PITCH], dtype=torch.float64))
        for name in ("handle", "moving_front"):  # the library's name, a reconstruction's
            if name in kps:
                link, p, q = kps[name]
                if "orientation" not in self.packages["oven"]["keypoints"][name]:  # level, from the front
                    q = np.array([0.5, 0.5, 0.5, 0.5])
                kps[name] = (link, p, quat_mul(torch.as_tensor(q, dtype=torch.float64)[None], t)[0].numpy())
        return kps

    def derived_keypoint(self, obj: str, name: str):
        """``handle_open``: the handle grasp where it is with the door at ``OPEN_TARGET`` (ground
        truth, about the door's hinge)."""
        dm = self.door_model
        cab = self.oven.pose
        if name == "handle_open":
            p, q = self.keypoint_pose(obj, "handle")
            axis = quat_to_matrix(cab.q) @ torch.as_tensor(dm.axis, dtype=torch.float32, device=self.device)
            hinge = (cab * Pose.create_from_pq(p=torch.as_tensor(dm.origin, dtype=torch.float32, device=self.device)[None])).p
            turn = axis_angle_to_quat(axis, (OPEN_TARGET - self.door_angle))
            R = quat_to_matrix(turn)
            return hinge + (R @ (p - hinge)[..., None])[..., 0], quat_mul(turn, q)
        raise KeyError(f"{ENV_ID}: no derived keypoint {name!r} of {obj!r}; valid: {self.DERIVED_KEYPOINTS[obj]}")

    # ------------------------------------------------------------------ state
    def tcp_to_surface(self, which: str) -> torch.Tensor:
        entity = _part(self, which)
        return self._memoised(("surface", which), lambda: distance_to_points(
            self.agent.tcp_pose.p, entity.pose.to_transformation_matrix(), self._surface[which]))

    def handle_grasped(self) -> torch.Tensor:
        """The judge's grasp_handle: the door held, the TCP within 2 cm of the handle keypoint's
        line along the bar."""
        p, _ = self.keypoint_pose("oven", "handle")
        bar = quat_to_matrix(self.door_link.pose.q)[:, :, 1]  # the door frame's y: along the bar
        d = self.agent.tcp_pose.p - p
        off = torch.linalg.norm(d - (d * bar).sum(-1, keepdim=True) * bar, dim=-1)
        return (off <= 0.02) & self.grasped(self.door_link)

    def _bread_in_carcass(self) -> torch.Tensor:
        def f():
            c = self.bread.pose * Pose.create_from_pq(p=torch.tensor([[0.0, 0.0, 0.025]], device=self.device).expand(self.num_envs, 3))
            return (self.oven.pose.inv() * c).p

        return self._memoised("bread_in_carcass", f).clone()

    @property
    def bread_in_oven(self) -> torch.Tensor:
        """[N] bool: the bread's centre inside the cavity box."""
        p = self._bread_in_carcass()
        lo, hi = self._cavity
        return ((p >= lo) & (p <= hi)).all(-1)

    def bread_to_cavity(self) -> torch.Tensor:
        return distance_to_box(self._bread_in_carcass(), *self._cavity)

    # ------------------------------------------------------------------ task
    def _evaluate_task(self) -> dict[str, torch.Tensor]:
        inside = self.bread_in_oven
        door_open = self.door_angle >= DOOR_OPEN
        success = inside & door_open & ~self.grasped(self.bread)
        return {"success": success, "door_angle": self.door_angle, "door_open": door_open, "bread_in_oven": inside}

    def _task_obs(self) -> dict[str, torch.Tensor]:
        hp, hq = self.keypoint_pose("oven", "handle")
        return dict(door_angle=self.door_angle[:, None], bread_pose=self.bread.pose.raw_pose,
                    handle_pose=torch.cat([hp, hq], -1))

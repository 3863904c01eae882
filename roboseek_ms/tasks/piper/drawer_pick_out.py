"""RoboSeek-DrawerPickOut-v1 (AgileX Piper): open the drawer, pick the banana out, put it on the plate
(the paper's Piper "Drawer Placing": "open the drawer and pick item out")."""

from __future__ import annotations

import numpy as np
import sapien
import torch
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.pose import Pose

from roboseek_ms.rewardgen.runtime import Quantity, state_reward
from roboseek_ms.tasks.assets import build_asset
from roboseek_ms.tasks.base import RoboSeekTaskEnv, TaskSpec
from roboseek_ms.tasks.motion import CLOSED, GRIP_STEPS, OPEN, RELEASE_HEIGHT, Waypoint, line, step_motion
from roboseek_ms.tasks.objects import HANDLE_ALIASES, DrawerModel, DrawerTask, surface_points
from roboseek_ms.tasks.rewards import distance_to_points
from roboseek_ms.tasks.scene import build_tabletop
from roboseek_ms.tasks.steps import TaskStep
from roboseek_ms.utils.geometry import axis_angle_to_quat, quat_mul, quat_to_matrix, yaw_quat

ENV_ID = "RoboSeek-DrawerPickOut-v1"
SPEC = TaskSpec(ENV_ID, objects=("drawer_cabinet", "banana", "plate"), robots=("piper",),
                capture={"drawer_cabinet": {"qpos": {"drawer_joint": 0.15}, "template": "drawer"}})
HANDLE_TILT = 0.47
"""rad the handle grasp's approach is pitched down from the horizontal (1.1 rad from vertical):
the Piper reaches no horizontal approach at a drawer handle's height (tasks.md, 4.2)."""
ITEM_TILT = 0.4
"""rad the item grasp's approach leans from straight down toward +x (away from the robot), about
the closing axis (across the banana, which lies along the drawer): the Piper turns from the
handle grasp to a straight-down one near its base poorly (measured: the turn in place ended far
off and the hand swept the drawer shut)."""
GRASP_DEPTH = {"handle": 0.016, "banana": 0.012}
"""m the grasps' TCP goes past the keypoint along the approach: the Piper's TCP lies on its
fingertips' plane, and a bar (or a banana) held at the very tips is squeezed out of them (measured:
the drawer's square bar slipped out at the first pull)."""
BANANA_BEHIND = 0.05
"""m from the carcass's front (at the target opening) to the banana's middle: the fingers' 56 mm
width and a margin in front of the carcass."""
RELEASE_CLEARANCE = 0.06  # m above the plate's centre keypoint where the banana is let go
CLEAR_HEIGHT = 0.27  # m: the TCP's height over the drawer's front panel (its top at most 0.22)
PULL_PIECE = 0.03  # m: open_drawer's pull goes along a line in pieces of at most this
IDENTITY = (1.0, 0.0, 0.0, 0.0)
ON_PLATE_MARGIN = 0.03  # m inside the plate's rim
ON_PLATE_HEIGHT = 0.05  # m above the plate's centre keypoint, at most


def pull_offset(opening: float, tilt: float = HANDLE_TILT) -> tuple[float, float, float]:
    """open_drawer's nominal offset in the handle grasp's TCP frame (z the approach, pitched ``tilt``
    down from the horizontal into the drawer; y across the bar, up and in): a pull of ``opening``
    straight out along the drawer's axis, level."""
    return (0.0, -opening * float(np.sin(tilt)), -opening * float(np.cos(tilt)))


def pull_motion(pos: torch.Tensor, quat: torch.Tensor, memory: dict) -> list[Waypoint]:
    """open_drawer's waypoints: from where the handle grasp ended along a line to the keypoint, in
    pieces, fingers closed (a joint-space move would leave the drawer's axis), then a moment more."""
    start = memory["grasp_handle"].tcp_pos.to(pos) if "grasp_handle" in memory else pos
    return [*line(start, pos, quat, CLOSED, PULL_PIECE, tol=0.01, max_steps=20)[:-1],
            Waypoint(pos, quat, CLOSED, 0.005, 60), Waypoint(pos, quat, CLOSED, hold=6)]


def item_grasp_motion(pos: torch.Tensor, quat: torch.Tensor, memory: dict) -> list[Waypoint]:
    """grasp_item's waypoints: up over the drawer's front panel first (``CLEAR_HEIGHT``, above
    where the pull ended, the robot's own record), level to above the grasp, then the default
    grasp (the back-off point along the approach, in, close). The default way there goes level
    at the height the hand let go of the handle, through the front panel (measured: drawers
    pushed shut)."""
    grasp = step_motion(_DefaultGrasp, pos, quat)
    if "open_drawer" not in memory:
        return grasp
    start = memory["open_drawer"].tcp_pos.to(pos).clone()
    start[:, 2] = torch.clamp(start[:, 2], min=CLEAR_HEIGHT)
    over = grasp[0].pos.clone()
    over[:, 2] = torch.clamp(over[:, 2], min=CLEAR_HEIGHT)
    return [Waypoint(start, quat, OPEN, 0.03, 60, via=True), Waypoint(over, quat, OPEN, 0.03, 60, via=True), *grasp]


def release_motion(pos: torch.Tensor, quat: torch.Tensor, memory: dict) -> list[Waypoint]:
    """place_item's waypoints for the plate's centre keypoint: over it, down to RELEASE_CLEARANCE
    above it, let go. The hand keeps the pitch it grasped the item with (the Piper holds a
    straight-down pose poorly near its base), turned about the vertical toward the plate."""
    up = torch.tensor([0.0, 0.0, 1.0], device=pos.device)
    q = quat
    if "grasp_item" in memory:
        g = memory["grasp_item"]
        q_grasp, p_grasp = g.tcp_quat.to(pos), g.tcp_pos.to(pos)
        turn = torch.atan2(pos[:, 1], pos[:, 0]) - torch.atan2(p_grasp[:, 1], p_grasp[:, 0])
        q = quat_mul(yaw_quat(turn), q_grasp)
    at = pos + RELEASE_CLEARANCE * up
    return [Waypoint(at + RELEASE_HEIGHT * up, q, CLOSED, 0.02, 60), Waypoint(at, q, CLOSED, 0.01, 40),
            Waypoint(at, q, OPEN, hold=GRIP_STEPS)]


class _DefaultGrasp:
    """The gripper mode grasp_item's own motion starts from (:func:`step_motion`'s default)."""

    motion = None
    gripper = "open_then_close"


def _part(e, which: str):
    return e.drawer_link if which == "drawer" else e.banana


PARTS = ("drawer", "banana")
REWARD_STATE = (
    Quantity("drawer_opening", "[N]", "m", "how far the drawer is pulled out of its cabinet (0: closed)",
             read=lambda e, _: e.drawer_opening),
    Quantity("drawer_target", "scalar", "m", "the opening the task pulls the drawer to",
             read=lambda e, _: e.drawer_target),
    Quantity("grasped", "[N]", "bool", "the gripper holds the part (the drawer's moving link, or the banana)",
             PARTS, read=lambda e, a: e.grasped(_part(e, a))),
    Quantity("tcp_to_surface", "[N]", "m", "from the TCP (between the fingertips) to the nearest point of the "
             "part's surface", PARTS, read=lambda e, a: e.tcp_to_surface(a)),
    Quantity("banana_in_drawer", "[N]", "bool", "the banana's centre line inside the drawer's tray",
             read=lambda e, _: e.banana_in_drawer),
    Quantity("banana_on_plate", "[N]", "bool", "the banana's centre over the plate (inside its rim) and resting "
             "low on it", read=lambda e, _: e.banana_on_plate),
    Quantity("banana_to_plate", "[N]", "m", "from the banana's centre to the plate's disc, horizontally (0 over "
             "it)", read=lambda e, _: e.banana_to_plate()),
    Quantity("tcp_pos", "[N, 3]", "m", "the TCP's position in the world frame (z up, the table top at z = 0)",
             read=lambda e, _: e.agent.tcp_pose.p),
    Quantity("part_pos", "[N, 3]", "m", "the part's origin in the world frame", PARTS,
             read=lambda e, a: _part(e, a).pose.p),
)
"""What a reward of Drawer Pick-Out may read (:mod:`roboseek_ms.rewardgen.runtime`)."""


@state_reward(REWARD_STATE)
def reward_grasp_handle(s):
    """Held, plus an exponential kernel of the fingers' distance to the drawer."""
    held = s.grasped("drawer").float()
    return held + 0.5 * torch.exp(-s.tcp_to_surface("drawer") / 0.03)


@state_reward(REWARD_STATE)
def reward_open_drawer(s):
    """The drawer's opening (m)."""
    return s.drawer_opening


@state_reward(REWARD_STATE)
def reward_grasp_item(s):
    """Held, plus an exponential kernel of the fingers' distance to the banana."""
    held = s.grasped("banana").float()
    return held + 0.5 * torch.exp(-s.tcp_to_surface("banana") / 0.03)


@state_reward(REWARD_STATE)
def reward_place_item(s):
    """On the plate and let go, less the banana's distance to the plate."""
    return (s.banana_on_plate & ~s.grasped("banana")).float() - s.banana_to_plate


@register_env(ENV_ID, max_episode_steps=1000)
class DrawerPickOutEnv(DrawerTask, RoboSeekTaskEnv):
    """
    **Task description:** the AgileX Piper opens the cabinet's drawer by its handle, picks the
    banana lying in the drawer out and puts it on the plate beside the cabinet.

    **Steps** (``task_steps``, in order): ``grasp_handle`` (perceived: the handle, approached
    pitched ``HANDLE_TILT`` down, fingers closing across the bar), ``open_drawer`` (derived: a level
    pull in the handle grasp's frame), ``grasp_item`` (perceived: the banana, from above leaning
    ``ITEM_TILT`` away from the robot, fingers across it), ``place_item`` (perceived: the plate's
    centre; let go ``RELEASE_CLEARANCE`` above it). No close: the paper's task ends with the item out.

    **Randomizations:** the cabinet's x/y/yaw (its handle ``handle_x`` = 0.47 m in front of the
    base with the drawer closed, 0.29 m when open by 0.18 m: where the Piper reaches the bar from
    the front); the banana in the tray, along the drawer (yaw +- 15 degrees), its middle 4.2 to 5.8 cm
    in front of the carcass once the drawer is open by ``drawer_target``; the plate's
    x/y on the table beside the opened drawer; the robot's rest pose plus small joint noise.
    Proxy-real also draws the objects' and the robot's physics per episode.

    **Success conditions:** the banana on the plate (its centre within the plate's radius less 3 cm,
    at most 5 cm above the plate's centre keypoint), out of the drawer's tray, released.

    **Observations:** agent state, ``tcp_pose``, ``step_index`` and the ground-truth
    ``drawer_opening``, ``banana_pose``, ``handle_pose``, ``plate_pose`` (for training and tests; a
    method in proxy-real sees none of them).
    """

    SPEC = SPEC
    REWARD_STATE = REWARD_STATE
    SUPPORTED_ROBOTS = list(SPEC.robots)
    TASK_CAMERA = ([0.0, -0.5, 0.7], [0.35, -0.08, 0.05])
    RENDER_CAMERA = ([0.0, -0.95, 0.75], [0.4, -0.05, 0.1])
    KEYPOINT_ALIASES = {"drawer_cabinet": {"handle": HANDLE_ALIASES}, "banana": {"grasp": ("grasp", "top")},
                        "plate": {"center": ("center", "top")}}
    DERIVED_KEYPOINTS = {"drawer_cabinet": ("handle_open",), "banana": (), "plate": ()}

    def __init__(self, *args, robot_uids: str = "piper", drawer_target: float = 0.18, handle_x: float = 0.47,
                 placement_jitter: tuple = (0.015, 0.03, 0.08), **kwargs):
        self.placement_jitter = tuple(map(float, placement_jitter))
        self.handle_x = float(handle_x)
        self._drawer_target = float(drawer_target)
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    def _make_steps(self) -> tuple[TaskStep, ...]:
        self.drawer_model = DrawerModel(self.packages["drawer_cabinet"])
        self.drawer_target = float(min(self._drawer_target, self.drawer_model.limits[1]))
        return (
            TaskStep("grasp_handle", "drawer_cabinet", "handle", "open_then_close", orient="front",
                     reward=reward_grasp_handle, success=lambda e: e.handle_grasped_at_handle(), budget=170,
                     doc="the fingers closed on the drawer's handle, holding the drawer"),
            TaskStep("open_drawer", "drawer_cabinet", "handle_open", "closed", frame="grasp_handle",
                     offset=(pull_offset(self.drawer_target), IDENTITY), reward=reward_open_drawer,
                     success=lambda e: e.drawer_opening >= e.drawer_target - 0.01, budget=100, motion=pull_motion,
                     doc="the drawer pulled open to drawer_target (within 1 cm)"),
            TaskStep("grasp_item", "banana", "grasp", "open_then_close", orient="top_down_across",
                     reward=reward_grasp_item, success=lambda e: e.grasped(e.banana), budget=260,
                     motion=item_grasp_motion,
                     doc="the banana held in the gripper"),
            TaskStep("place_item", "plate", "center", "release", reward=reward_place_item,
                     success=lambda e: e.banana_on_plate & ~e.banana_in_drawer & ~e.grasped(e.banana), budget=150,
                     motion=release_motion, doc="the banana let go on the plate, out of the drawer"),
        )

    # ------------------------------------------------------------------ scene
    def _load_task_scene(self, options: dict):
        build_tabletop(self.scene)
        dirs = self.package_dirs
        self.cabinet = build_asset(self.scene, dirs["drawer_cabinet"], name="drawer_cabinet",
                                   initial_pose=sapien.Pose([0.65, 0.0, 0.0]))
        self.banana = build_asset(self.scene, dirs["banana"], name="banana", initial_pose=sapien.Pose([0.4, 0.0, 0.03]))
        self.plate = build_asset(self.scene, dirs["plate"], name="plate", initial_pose=sapien.Pose([0.2, -0.28, 0.0]))
        self.objects = {"drawer_cabinet": self.cabinet, "banana": self.banana, "plate": self.plate}
        dm = self.drawer_model
        self.drawer_link = self.cabinet.links_map[dm.link_name]
        self._drawer_qidx = self.cabinet.active_joints_map[dm.joint_name].active_index[0]
        self._surface = {
            "drawer": torch.as_tensor(surface_points(self.packages["drawer_cabinet"], dm.link_name), device=self.device),
            "banana": torch.as_tensor(surface_points(self.packages["banana"]), device=self.device)}
        plate_pts = surface_points(self.packages["plate"])
        self.plate_radius = float(np.linalg.norm(plate_pts[:, :2], axis=-1).max())

    def _place(self, env_idx: torch.Tensor, rng) -> None:
        b = len(env_idx)
        jx, jy, jyaw = self.placement_jitter
        dm = self.drawer_model
        f32 = dict(dtype=torch.float32)
        h = dm.handle_in_root
        cab = np.stack([self.handle_x - h[0] + rng.uniform(-jx, jx), -h[1] + rng.uniform(-jy, jy), np.zeros(b)], -1)
        cab_yaw = np.asarray(rng.uniform(-jyaw, jyaw)).reshape(b)
        cab_pose = Pose.create_from_pq(p=torch.as_tensor(cab, **f32), q=yaw_quat(torch.as_tensor(cab_yaw, **f32)))
        self.cabinet.set_pose(cab_pose)
        self.cabinet.set_qpos(torch.zeros(b, self.cabinet.max_dof))
        self.cabinet.set_qvel(torch.zeros(b, self.cabinet.max_dof))
        # the banana in the closed drawer's frame (x into the cabinet, the front face at x 0), along
        # the drawer (lying across it, it rolled over at the pull's start: measured), its middle
        # BANANA_BEHIND in front of the carcass at the target opening, where the hand reaches it,
        # on the tray's floor; composed with the cabinet's pose by hand (link poses follow
        # set_qpos only after a physics step)
        origin = np.asarray(self._drawer_joint["origin"]["xyz"], float)
        floor = float(dm.keypoints["inside"][1][2]) - 0.03
        behind = np.asarray(self.drawer_target - BANANA_BEHIND + rng.uniform(-0.008, 0.008)).reshape(b, 1)
        local = (dm.body_front - behind) * dm.axis[None]
        local[:, 1] += rng.uniform(-jy, jy)
        local[:, 2] = floor + 0.002
        ban_yaw = np.asarray(rng.uniform(-0.26, 0.26)).reshape(b)
        in_cab = Pose.create_from_pq(p=torch.as_tensor(origin[None] + local, **f32),
                                     q=yaw_quat(torch.as_tensor(ban_yaw, **f32)))
        ban_pose = cab_pose * in_cab
        self.banana.set_pose(ban_pose)
        self.banana.set_linear_velocity(torch.zeros(b, 3))
        self.banana.set_angular_velocity(torch.zeros(b, 3))
        plate = np.stack([0.20 + rng.uniform(-0.02, 0.02), -0.28 + rng.uniform(-0.02, 0.02), np.zeros(b)], -1)
        plate_yaw = np.asarray(rng.uniform(-np.pi, np.pi)).reshape(b)
        self.plate.set_pose(Pose.create_from_pq(p=torch.as_tensor(plate, **f32), q=yaw_quat(torch.as_tensor(plate_yaw, **f32))))
        self.plate.set_linear_velocity(torch.zeros(b, 3))
        self.plate.set_angular_velocity(torch.zeros(b, 3))
        self.placements = {"cabinet_pos": cab, "cabinet_yaw": cab_yaw, "banana_in_cabinet": local,
                           "banana_yaw": ban_yaw, "plate_pos": plate}

    @property
    def _drawer_joint(self) -> dict:
        return next(j for j in self.packages["drawer_cabinet"]["joints"] if j["name"] == self.drawer_model.joint_name)

    # ------------------------------------------------------------------ keypoints
    def _model_keypoints(self, obj: str) -> dict:
        """The handle and the banana's grasp with the Piper's orientations: the handle's approach
        pitched ``HANDLE_TILT`` down (about the bar, the TCP's x), the banana's leaning ``ITEM_TILT``
        (about the TCP's y of a top-down grasp across it, the closing axis)."""
        if obj == "drawer_cabinet":
            kps = dict(self.drawer_model.keypoints)
            for name in HANDLE_ALIASES:
                if name in kps:
                    link, p, q = kps[name]
                    q = _turn_about(q, 0, HANDLE_TILT)
                    kps[name] = (link, p + GRASP_DEPTH["handle"] * _approach(q), q)
            return kps
        if obj == "banana":
            kp = self.packages["banana"]["keypoints"].get("grasp")
            if kp is None:
                return {}
            q = np.asarray(kp.get("orientation") or (0.0, 1.0, 0.0, 0.0), float)
            q = _turn_about(q, 1, ITEM_TILT)
            return {"grasp": (kp["link"], np.asarray(kp["position"], float) + GRASP_DEPTH["banana"] * _approach(q), q)}
        return {}

    def derived_keypoint(self, obj: str, name: str):
        """``handle_open``: the handle where it is when the drawer is open by ``drawer_target``
        (ground truth, from the drawer's joint)."""
        p, q = self.keypoint_pose(obj, "handle")
        return p + self._drawer_axis_world() * (self.drawer_target - self.drawer_opening)[:, None], q

    # ------------------------------------------------------------------ state
    def tcp_to_surface(self, which: str) -> torch.Tensor:
        """[N] m from the TCP to the nearest point of the drawer's moving link or the banana."""
        entity = _part(self, which)
        return self._memoised(("surface", which), lambda: distance_to_points(
            self.agent.tcp_pose.p, entity.pose.to_transformation_matrix(), self._surface[which]))

    def handle_grasped_at_handle(self) -> torch.Tensor:
        """The judge's grasp_handle: the drawer held, the TCP within 1.5 cm of the handle's bar."""
        p, _ = self.keypoint_pose("drawer_cabinet", "handle")
        rot = self.drawer_link.pose.to_transformation_matrix()[:, :3, :3]
        bar = rot @ torch.as_tensor(self.drawer_model.bar_axis, dtype=torch.float32, device=self.device)
        d = self.agent.tcp_pose.p - p
        half = self.drawer_model.bar_half_length
        along = (d * bar).sum(-1, keepdim=True).clamp(-half, half)
        return (torch.linalg.norm(d - along * bar, dim=-1) <= 0.015) & self.grasped(self.drawer_link)

    def _banana_centre(self) -> torch.Tensor:
        return self._memoised("banana_centre", lambda: self.keypoint_pose("banana", "grasp")[0])

    @property
    def banana_in_drawer(self) -> torch.Tensor:
        """[N] bool: the banana's centre line inside the drawer's tray box."""
        p = (self.drawer_link.pose.inv() * Pose.create_from_pq(p=self._banana_centre())).p
        dm = self.drawer_model
        lo = torch.as_tensor(dm.tray_lo, dtype=torch.float32, device=self.device)
        hi = torch.as_tensor(dm.tray_hi, dtype=torch.float32, device=self.device)
        return ((p >= lo) & (p <= hi)).all(-1)

    def _banana_over_plate(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(horizontal distance [N], height above the plate's centre keypoint [N]) of the banana's centre."""
        c = self._banana_centre()
        pc, _ = self.keypoint_pose("plate", "center")
        return torch.linalg.norm((c - pc)[:, :2], dim=-1), (c - pc)[:, 2]

    @property
    def banana_on_plate(self) -> torch.Tensor:
        r, dz = self._banana_over_plate()
        return (r <= self.plate_radius - ON_PLATE_MARGIN) & (dz <= ON_PLATE_HEIGHT) & (dz >= -0.02)

    def banana_to_plate(self) -> torch.Tensor:
        """[N] m from the banana's centre to the plate's disc (less the margin), horizontally."""
        r, _ = self._banana_over_plate()
        return (r - (self.plate_radius - ON_PLATE_MARGIN)).clamp(min=0.0)

    # ------------------------------------------------------------------ task
    def _evaluate_task(self) -> dict[str, torch.Tensor]:
        in_drawer = self.banana_in_drawer
        on_plate = self.banana_on_plate
        success = on_plate & ~in_drawer & ~self.grasped(self.banana)
        return {"success": success, "drawer_opening": self.drawer_opening, "banana_in_drawer": in_drawer,
                "banana_on_plate": on_plate}

    def _task_obs(self) -> dict[str, torch.Tensor]:
        hp, hq = self.keypoint_pose("drawer_cabinet", "handle")
        return dict(drawer_opening=self.drawer_opening[:, None], banana_pose=self.banana.pose.raw_pose,
                    handle_pose=torch.cat([hp, hq], -1), plate_pose=self.plate.pose.raw_pose)


def _turn_about(q: np.ndarray, axis: int, angle: float) -> np.ndarray:
    """wxyz ``q`` turned by ``angle`` about its own x (``axis`` 0) or y (1) axis."""
    a = torch.zeros(1, 3, dtype=torch.float64)
    a[0, axis] = 1.0
    t = axis_angle_to_quat(a, torch.tensor([angle], dtype=torch.float64))
    return quat_mul(torch.as_tensor(np.asarray(q, float))[None], t)[0].numpy()


def _approach(q: np.ndarray) -> np.ndarray:
    """The TCP's z axis (the approach) of a wxyz orientation, in the frame ``q`` is given in."""
    return quat_to_matrix(torch.as_tensor(np.asarray(q, float))[None])[0, :, 2].numpy()

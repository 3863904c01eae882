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
from roboseek_ms.tasks.motion import APPROACH_BACKOFF, APPROACH_PIECES, CLOSED, GRIP_STEPS, OPEN, RELEASE_HEIGHT, Waypoint, line
from roboseek_ms.tasks.objects import HANDLE_ALIASES, DrawerModel, DrawerTask, surface_points
from roboseek_ms.tasks.predicates import on_disc, to_disc
from roboseek_ms.tasks.rewards import TCP_POS, distance_to_points
from roboseek_ms.tasks.scene import build_tabletop
from roboseek_ms.tasks.steps import TaskStep
from roboseek_ms.utils.geometry import axis_angle_to_quat, matrix_to_quat, quat_mul, quat_slerp, quat_to_matrix, yaw_quat

ENV_ID = "RoboSeek-DrawerPickOut-v1"
DRAWER_TARGET = 0.22
"""m the drawer is pulled open (the judge's open_drawer: within 1 cm of it)."""
SPEC = TaskSpec(ENV_ID, objects=("drawer_cabinet", "banana", "plate"), robots=("piper",),
                # the interaction capture opens the drawer as far as the task pulls it: the
                # reconstruction's travel is the travel it saw (at 0.15 m the method's plan, clipped
                # to that limit, pulled 15 cm against the judge's 21: open_drawer 0 of 10)
                capture={"drawer_cabinet": {"qpos": {"drawer_joint": DRAWER_TARGET}, "template": "drawer"}})
HANDLE_TILT = 0.47
"""rad the handle grasp's approach is pitched down from the horizontal (1.1 rad from vertical):
the Piper reaches no horizontal approach at a drawer handle's height (tasks.md, 4.2)."""
ITEM_TILT = 0.5
"""rad the item grasp's approach leans from straight down away from the robot, about the closing
axis (level, across the banana, which lies along the drawer), and so on the way to the plate.
Closing level, the Piper reaches only one of the two half-turns about the approach broadly (the
other needs its last joint past its +-2.09 rad: a band about 0.1 rad wide at each height; the
reach search found 0.3 to 1.1 rad of lean reached at x 0.3-0.45 m, z 0.04-0.2 m in the first,
and straight down nowhere in either): :func:`lean` picks it."""
ITEM_TURN_PIECES = 6  # the transition's turn to the item grasp's orientation, over the drawer
PANEL_CLEAR = 0.22  # m: the TCP's height over the drawer's front panel (its top at 0.18 to 0.22)
ENTRY_RISE = 0.10  # m above the item grasp's back-off point where the hand comes in from
RETREAT = 0.03  # m the hand backs off along the pull after letting go of the handle
RETREAT_RISE = 0.12  # m it then rises, over the drawer's front panel
RETREAT_PITCH = (0.2, 0.7)
"""rad the retreat (and then the rise) pitches the handle grasp's approach further down (about the bar): near its
base the Piper reaches the handle's own pitch only within a few cm (its reach search)."""
GRASP_DEPTH = {"handle": 0.016, "banana": -0.005}
"""m the grasps' TCP goes past the keypoint along the approach: the Piper's TCP lies on its
fingertips' plane, and a bar (or a banana) held at the very tips is squeezed out of them (measured:
the drawer's square bar slipped out at the first pull)."""
PANEL_THICKNESS = 0.012  # m: the library drawer's front panel
"""The banana's middle lies in the middle of the gap between the front panel and the carcass at
the target opening: lifted straight up out of it, its ends clear both (the seed-0 banana is 19 cm
long: nearer the carcass, its end under the carcass top caught, and backing out first, the panel
held it; measured: the banana wrenched out of the fingers)."""
RELEASE_CLEARANCE = 0.06  # m above the plate's centre keypoint where the banana is let go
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


def lean(pos: torch.Tensor, quat: torch.Tensor, tilt: float = ITEM_TILT) -> torch.Tensor:
    """Orientations [N, 4] at ``pos`` [N, 3] closing along ``quat``'s closing axis (TCP y), levelled,
    the approach leaning ``tilt`` rad from straight down away from the robot's base, in the
    half-turn about the approach the Piper reaches (the TCP's y = up x the lean's direction)."""
    R = quat_to_matrix(quat)
    y = R[:, :, 1].clone()
    y[:, 2] = 0.0
    y = y / torch.linalg.norm(y, dim=-1, keepdim=True).clamp(min=1e-9)
    up = torch.zeros_like(y)
    up[:, 2] = 1.0
    d = torch.cross(y, up, dim=-1)
    d = torch.where(((d[:, :2] * pos[:, :2]).sum(-1) < 0)[:, None], -d, d)
    y = torch.cross(up, d, dim=-1)
    z = float(np.sin(tilt)) * d - float(np.cos(tilt)) * up
    return matrix_to_quat(torch.stack([torch.cross(y, z, dim=-1), y, z], -1))


def item_grasp_points(pos: torch.Tensor, quat: torch.Tensor) -> list[tuple[str, torch.Tensor, torch.Tensor]]:
    """grasp_item's poses (name, pos, quat): in from ``ENTRY_RISE`` above the back-off point, the
    back-off point ``APPROACH_BACKOFF`` out along the approach, in along it, the grasp; each
    leaning as the Piper reaches at its height (:func:`reach_lean`), closing as ``quat``."""
    q = lean(pos, quat)
    pos = pos + GRASP_DEPTH["banana"] * quat_to_matrix(q)[:, :, 2]
    back = pos - APPROACH_BACKOFF * quat_to_matrix(q)[:, :, 2]
    up = torch.zeros_like(pos)
    up[:, 2] = 1.0
    pts = [("entry", back + ENTRY_RISE * up), ("back-off", back)]
    pts += [(f"in {i}", back + (pos - back) * (i / APPROACH_PIECES)) for i in range(1, APPROACH_PIECES)]
    return [(n, p, lean(p, quat)) for n, p in pts] + [("grasp", pos, q)]


def item_grasp_motion(pos: torch.Tensor, quat: torch.Tensor, memory: dict) -> list[Waypoint]:
    """grasp_item's waypoints (:func:`item_grasp_points`), then close."""
    pts = item_grasp_points(pos, quat)
    (_, pe, qe), (_, pb, qb), *line_in, (_, pg, qg) = pts
    return [Waypoint(pe, qe, OPEN, 0.02, 60, via=True), Waypoint(pb, qb, OPEN, 0.015, 60),
            *[Waypoint(p, q, OPEN, 0.008, 20) for _, p, q in line_in],
            Waypoint(pg, qg, OPEN, 0.006, 40), Waypoint(pg, qg, CLOSED, hold=GRIP_STEPS, grasp=True)]


def pull_axis(tcp_p: torch.Tensor, memory: dict) -> torch.Tensor:
    """[N, 3] the pull's direction, level, from the robot's own record (where the handle grasp and
    the pull ended); toward the base where there is none."""
    if "grasp_handle" in memory and "open_drawer" in memory:
        u = memory["open_drawer"].tcp_pos.to(tcp_p) - memory["grasp_handle"].tcp_pos.to(tcp_p)
    else:
        u = -tcp_p.clone()
    u[:, 2] = 0.0
    return u / torch.linalg.norm(u, dim=-1, keepdim=True).clamp(min=1e-9)


def retreat_points(tcp_p: torch.Tensor, tcp_q: torch.Tensor, memory: dict) -> list[tuple[str, torch.Tensor, torch.Tensor]]:
    """From the let-go handle: ``RETREAT`` back along the pull (level: the open fingers slide
    off the bar toward the robot, and whatever they catch pulls the drawer further open, never
    shut), pitching down ``RETREAT_PITCH``, then ``RETREAT_RISE`` up over the front panel."""
    back = tcp_p + RETREAT * pull_axis(tcp_p, memory)
    up = back.clone()
    up[:, 2] += RETREAT_RISE
    x = torch.zeros_like(tcp_p)
    x[:, 0] = 1.0
    q = [quat_mul(tcp_q, axis_angle_to_quat(x, torch.full((len(tcp_p),), a, dtype=tcp_p.dtype))) for a in RETREAT_PITCH]
    return [("retreat", back, q[0]), ("rise", up, q[1])]


def turn_points(pu: torch.Tensor, qu: torch.Tensor, pos: torch.Tensor, quat: torch.Tensor) -> list:
    """From the top of the retreat (``pu``, ``qu``) over the front panel to the item grasp's
    entry, turning on the way, climbing to ``PANEL_CLEAR`` (the finger blocks hang below a leaning
    TCP: 20 mm under the TCP they dragged the panel shut, measured), the entry below that point
    where it is lower."""
    (_, pe, qe), *_ = item_grasp_points(pos, quat)
    top = torch.clamp(torch.maximum(pu[:, 2:], pe[:, 2:]), min=PANEL_CLEAR)
    b = torch.cat([pe[:, :2], top], -1)
    return [(pu + (b - pu) * (i / ITEM_TURN_PIECES), quat_slerp(qu, qe, i / ITEM_TURN_PIECES))
            for i in range(1, ITEM_TURN_PIECES + 1)]


def item_transition(previous, tcp_p, tcp_q, pos, quat, memory) -> list[Waypoint]:
    """grasp_item's transition from the pulled handle: let go, :func:`retreat_points` (the
    default backs off along the tilted approach and rises turning in place near the Piper's
    base, which swept the open drawer shut: 6 of 10 seeds)."""
    (_, pr, qr), (_, pu, qu) = retreat_points(tcp_p, tcp_q, memory)
    w = [Waypoint(tcp_p, tcp_q, OPEN, hold=GRIP_STEPS // 2 + 2)]
    w += line(tcp_p, pr, qr, OPEN, 0.02, tol=0.01, max_steps=20)
    # up in pieces, pitching on the way (not via points: a joint-space jump to the top swept the
    # drawer 4 cm shut)
    w += [Waypoint(pr + (pu - pr) * (i / 4), quat_slerp(qr, qu, i / 4), OPEN, 0.015, 25) for i in range(1, 5)]
    # then over to the item's entry, turning on the way, high (not via points either: dropped
    # where the turn's middle is out of reach, the jump to the item came down through the panel)
    for p, q in turn_points(pu, qu, pos, quat):
        w.append(Waypoint(p, q, OPEN, 0.02, 25))
    return w


LIFT_TO = 0.25  # m: the TCP's height the banana is lifted to, straight up, before it is carried
LIFT_PIECES = 4


def place_transition(previous, tcp_p, tcp_q, pos, quat, memory) -> list[Waypoint]:
    """place_item's transition from the item grasp: the banana lifted straight up to ``LIFT_TO``
    (its ends clear the front panel and the carcass top), in pieces, holding the orientation (the
    default lifts along the leaning approach, back toward the robot: the banana's front end
    caught the panel, measured)."""
    top = tcp_p.clone()
    top[:, 2] = torch.clamp(top[:, 2], min=LIFT_TO)
    return [Waypoint(tcp_p + (top - tcp_p) * (i / LIFT_PIECES), tcp_q, CLOSED, 0.015, 25) for i in range(1, LIFT_PIECES + 1)]


def release_motion(pos: torch.Tensor, quat: torch.Tensor, memory: dict) -> list[Waypoint]:
    """place_item's waypoints for the plate's centre keypoint: over it, down to RELEASE_CLEARANCE
    above it, let go. The hand keeps the pitch it grasped the item with (the Piper holds a
    straight-down pose poorly near its base), turned about the vertical toward the plate."""
    (_, po, qo), (_, pa, qa) = release_points(pos, quat, memory)
    return [Waypoint(po, qo, CLOSED, 0.02, 60), Waypoint(pa, qa, CLOSED, 0.01, 40),
            Waypoint(pa, qa, OPEN, hold=GRIP_STEPS)]


def release_points(pos: torch.Tensor, quat: torch.Tensor, memory: dict) -> list[tuple[str, torch.Tensor, torch.Tensor]]:
    """place_item's poses (name, pos, quat): ``RELEASE_HEIGHT`` over the release point, and the
    release point ``RELEASE_CLEARANCE`` above the plate's centre keypoint; the closing axis the
    grasp's turned about the vertical toward the plate, leaning as the Piper reaches there."""
    up = torch.zeros_like(pos)
    up[:, 2] = 1.0
    q = quat
    if "grasp_item" in memory:
        g = memory["grasp_item"]
        q_grasp, p_grasp = g.tcp_quat.to(pos), g.tcp_pos.to(pos)
        turn = torch.atan2(pos[:, 1], pos[:, 0]) - torch.atan2(p_grasp[:, 1], p_grasp[:, 0])
        q = quat_mul(yaw_quat(turn), q_grasp)
    at = pos + RELEASE_CLEARANCE * up
    over = at + RELEASE_HEIGHT * up
    return [("over the plate", over, lean(over, q)), ("release", at, lean(at, q))]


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
    TCP_POS,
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
    ``ITEM_TILT`` away from the robot, fingers across it; its own transition backs off along the
    pull, rises and turns over the front panel), ``place_item`` (perceived: the plate's centre;
    lifted straight up first, let go ``RELEASE_CLEARANCE`` above it). No close: the paper's task
    ends with the item out.

    **Randomizations:** the cabinet's x/y/yaw (its handle ``handle_x`` = 0.47 m in front of the
    base with the drawer closed, 0.25 m when open by 0.22 m: where the Piper reaches the bar from
    the front); the banana in the tray, along the drawer (yaw +- 9 degrees), its middle in the
    middle of the gap between the front panel and the carcass (+- 4 mm) once the drawer is open
    by ``drawer_target``; the plate's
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

    def __init__(self, *args, robot_uids: str = "piper", drawer_target: float = DRAWER_TARGET, handle_x: float = 0.47,
                 placement_jitter: tuple = (0.015, 0.03, 0.08), **kwargs):
        self.placement_jitter = tuple(map(float, placement_jitter))
        self.handle_x = float(handle_x)
        self._drawer_target = float(drawer_target)
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    def _make_steps(self) -> tuple[TaskStep, ...]:
        self.drawer_model = DrawerModel(self.packages["drawer_cabinet"])
        self.drawer_target = float(min(self._drawer_target, self.drawer_model.limits[1]))
        return (
            TaskStep("grasp_handle", "drawer_cabinet", "handle", "open_then_close", orient="front", tilt=HANDLE_TILT,
                     reward=reward_grasp_handle, success=lambda e: e.handle_grasped_at_handle(), budget=170,
                     doc="the fingers closed on the drawer's handle, holding the drawer"),
            TaskStep("open_drawer", "drawer_cabinet", "handle_open", "closed", frame="grasp_handle",
                     offset=(pull_offset(self.drawer_target), IDENTITY), reward=reward_open_drawer,
                     success=lambda e: e.drawer_opening >= e.drawer_target - 0.01, budget=100, motion=pull_motion,
                     doc="the drawer pulled open to drawer_target (within 1 cm)"),
            TaskStep("grasp_item", "banana", "grasp", "open_then_close", orient="top_down_across",
                     reward=reward_grasp_item, success=lambda e: e.grasped(e.banana), budget=260,
                     motion=item_grasp_motion, transition=item_transition,
                     doc="the banana held in the gripper"),
            TaskStep("place_item", "plate", "center", "release", reward=reward_place_item,
                     success=lambda e: e.banana_on_plate & ~e.banana_in_drawer & ~e.grasped(e.banana), budget=150,
                     motion=release_motion, transition=place_transition, doc="the banana let go on the plate, out of the drawer"),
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
        # in the middle of the gap between the front panel and the carcass at the target opening,
        # on the tray's floor; composed with the cabinet's pose by hand (link poses follow
        # set_qpos only after a physics step)
        origin = np.asarray(self._drawer_joint["origin"]["xyz"], float)
        floor = float(dm.keypoints["inside"][1][2]) - 0.03
        behind = np.asarray((self.drawer_target + PANEL_THICKNESS) / 2 + rng.uniform(-0.004, 0.004)).reshape(b, 1)
        local = (dm.body_front - behind) * dm.axis[None]
        local[:, 1] += rng.uniform(-jy, jy)
        local[:, 2] = floor + 0.002
        ban_yaw = np.asarray(rng.uniform(-0.15, 0.15)).reshape(b)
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
    @staticmethod
    def _drawer_keypoints(dm: DrawerModel) -> dict:
        """The drawer model's keypoints, the handle's approach pitched ``HANDLE_TILT`` down (about
        the bar, the TCP's x) and the keypoint ``GRASP_DEPTH`` past the bar along it."""
        kps = dict(dm.keypoints)
        for name in HANDLE_ALIASES:
            if name in kps:
                link, p, q = kps[name]
                q = _turn_about(q, 0, HANDLE_TILT)
                kps[name] = (link, p + GRASP_DEPTH["handle"] * _approach(q), q)
        return kps

    @classmethod
    def package_keypoints(cls, obj: str, pkg: dict) -> dict:
        """The drawer's keypoints as the sim world has them (:meth:`_drawer_keypoints`), so that a
        method registering its reconstruction reads the handle's grasp where the sim world's ground
        truth is: the package's own ``moving_front`` lies on the bar's face, 16 mm short of it
        along the approach (measured: the registered handle 28 mm short in x in the sim world)."""
        return cls._drawer_keypoints(DrawerModel(pkg)) if obj == "drawer_cabinet" else {}

    def _model_keypoints(self, obj: str) -> dict:
        """The handle (:meth:`_drawer_keypoints`) and the banana's grasp with the Piper's
        orientations: the banana's leaning ``ITEM_TILT`` (about the TCP's y of a top-down grasp
        across it, the closing axis)."""
        if obj == "drawer_cabinet":
            return self._drawer_keypoints(self.drawer_model)
        if obj == "banana":
            kp = self.packages["banana"]["keypoints"].get("grasp")
            if kp is None:
                return {}
            q = np.asarray(kp.get("orientation") or (0.0, 1.0, 0.0, 0.0), float)
            return {"grasp": (kp["link"], np.asarray(kp["position"], float), q)}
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

    @property
    def banana_on_plate(self) -> torch.Tensor:
        return on_disc(self._banana_centre(), self.keypoint_pose("plate", "center")[0], self.plate_radius, ON_PLATE_MARGIN,
                       ON_PLATE_HEIGHT)

    def banana_to_plate(self) -> torch.Tensor:
        """[N] m from the banana's centre to the plate's disc (less the margin), horizontally."""
        return to_disc(self._banana_centre(), self.keypoint_pose("plate", "center")[0], self.plate_radius, ON_PLATE_MARGIN)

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

"""RoboSeek-DrawerPlacing-v1 (Kinova Gen3): open the drawer, place the banana inside, close it."""

from __future__ import annotations

import numpy as np
import sapien
import torch
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.pose import Pose

from roboseek_ms.rewardgen.runtime import Quantity, state_reward
from roboseek_ms.tasks.assets import build_asset
from roboseek_ms.tasks.base import RoboSeekTaskEnv, TaskSpec
from roboseek_ms.tasks.motion import CLOSED, Waypoint, approach_axis, line
from roboseek_ms.tasks.objects import HANDLE_ALIASES, DrawerModel, DrawerTask, surface_points
from roboseek_ms.tasks.rewards import TCP_POS, distance_to_box, distance_to_points
from roboseek_ms.tasks.scene import build_tabletop
from roboseek_ms.tasks.steps import TaskStep
from roboseek_ms.utils.geometry import quat_mul, yaw_quat

ENV_ID = "RoboSeek-DrawerPlacing-v1"
SPEC = TaskSpec(ENV_ID, objects=("drawer_cabinet", "banana"), robots=("kinova_gen3",),
                capture={"drawer_cabinet": {"qpos": {"drawer_joint": 0.15}, "template": "drawer"}})
PUSH_HEIGHT = 0.05  # m above the handle where close_drawer pushes the front
PUSH_PIECE = 0.04  # m: close_drawer's push goes along a line in pieces of at most this
PUSH_STALL = 8  # control steps: the push's end (3 cm past where the carcass stops the drawer) ends
# once the hand gains nothing on it this long; held against the shut drawer, the actuator's hand
# drifted down and back and pulled the drawer open again (measured, seed 20014)
IDENTITY = (1.0, 0.0, 0.0, 0.0)
# The derived steps' nominal offsets, in the handle grasp's TCP frame (z into the drawer, y up,
# x = y cross z): the pull 15 cm back; the push from 5 cm above the handle and 3 cm in (the front
# face behind the library handle's 3 cm standoff), the TCP pointing down; over the tray 10.5 cm
# behind the opened handle and 6.7 cm above it, pointing down and turned a quarter. Measured once
# on the library drawer (the task designer's plan; CEM refines them in the reconstructed scene).
_DOWN_IN_GRASP = (0.5, 0.5, -0.5, 0.5)
_DOWN_QUARTER_IN_GRASP = (0.0, 0.0, -0.70710678, 0.70710678)


def push_motion(pos: torch.Tensor, quat: torch.Tensor, memory: dict) -> list[Waypoint]:
    """close_drawer's waypoints for a keypoint ``pos`` (the front where it is when closed), from
    what the robot did: the drawer opens along the handle grasp's approach axis reversed, and the
    front is now where the pull left the hand. Over the front and in front of it (robot side), down
    in front of it, then through the keypoint to a little past it (the carcass stops the drawer;
    the push ends where the hand is blocked), fingers closed."""
    g, o = memory["grasp_handle"], memory["open_drawer"]
    axis = -approach_axis(g.tcp_quat.to(pos))  # the opening direction, toward the robot
    pulled = ((o.tcp_pos.to(pos) - g.tcp_pos.to(pos)) * axis).sum(-1, keepdim=True).clamp(min=0.0)
    up = torch.tensor([0.0, 0.0, 1.0], device=pos.device)
    face = pos + axis * pulled
    start, end = face + 0.045 * axis, pos - 0.03 * axis
    return [Waypoint(face + 0.07 * axis + 0.08 * up, quat, CLOSED, 0.02, 50),
            Waypoint(start, quat, CLOSED, 0.01, 30), *line(start, end, quat, CLOSED, PUSH_PIECE)[:-1],
            Waypoint(end, quat, CLOSED, 0.005, 50, stall=PUSH_STALL)]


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
    Quantity("banana_to_tray", "[N]", "m", "from the banana's centre line to the tray's box (0 inside)",
             read=lambda e, _: e.banana_to_tray()),
    TCP_POS,
    Quantity("part_pos", "[N, 3]", "m", "the part's origin in the world frame", PARTS,
             read=lambda e, a: _part(e, a).pose.p),
)
"""What a reward of Drawer Placing may read (:mod:`roboseek_ms.rewardgen.runtime`): the
hand-written rewards below, and generated ones."""


# The hand-written task-completion rewards, over REWARD_STATE (the examples a language model is
# shown for the other steps, :mod:`roboseek_ms.rewardgen.prompt`).
@state_reward(REWARD_STATE)
def reward_grasp_handle(s):
    """Held, plus a kernel of the fingers' distance to the drawer."""
    return s.grasped("drawer").float() + 0.5 * (1 - torch.tanh(s.tcp_to_surface("drawer") / 0.05))


@state_reward(REWARD_STATE)
def reward_open_drawer(s):
    """The drawer's opening (m)."""
    return s.drawer_opening


@state_reward(REWARD_STATE)
def reward_grasp_banana(s):
    """Held, plus a kernel of the fingers' distance to the banana."""
    return s.grasped("banana").float() + 0.5 * (1 - torch.tanh(s.tcp_to_surface("banana") / 0.05))


@state_reward(REWARD_STATE)
def reward_place_banana(s):
    """In the tray, less the distance to it."""
    return s.banana_in_drawer.float() - s.banana_to_tray


@state_reward(REWARD_STATE)
def reward_close_drawer(s):
    """The drawer pushed in: minus its opening."""
    return -s.drawer_opening


@register_env(ENV_ID, max_episode_steps=1200)
class DrawerPlacingEnv(DrawerTask, RoboSeekTaskEnv):
    """
    **Task description:** the Kinova Gen3 opens the cabinet's drawer by its handle, picks the
    banana off the table, places it in the drawer and pushes the drawer shut.

    **Steps** (``task_steps``, in order): ``grasp_handle`` (perceived: the handle), ``open_drawer``
    (derived: a pull in the handle grasp's frame), ``grasp_banana`` (perceived: the banana),
    ``place_banana`` (derived: over the tray, in the frame where the pull ended), ``close_drawer``
    (derived: a push back in the handle grasp's frame).

    **Randomizations:** the cabinet's x/y/yaw (its handle ``handle_x`` = 0.69 m in front of the
    base with the drawer closed, 0.54 m when open by 0.15 m; the drawer front faces the robot: the
    Gen3 reaches a horizontal grasp at the handle's height from about 0.42 m out, but nearer than
    about 0.5 m its elbow is at its limit), and the banana's x/y/yaw on the table beside it, from
    the env's episode RNG; the robot's rest pose plus small joint noise. Proxy-real also draws the
    objects' and the robot's physics per episode (:mod:`roboseek_ms.tasks.world`).

    **Success conditions:** the banana inside the drawer's tray, released, and the drawer closed
    (opening < 1 cm).

    **Observations:** agent state, ``tcp_pose``, ``step_index`` and the ground-truth
    ``drawer_opening``, ``banana_pose``, ``handle_pose`` (for training and tests; a method in
    proxy-real sees none of them).
    """

    SPEC = SPEC
    REWARD_STATE = REWARD_STATE
    SUPPORTED_ROBOTS = list(SPEC.robots)
    PUSH_HEIGHT = PUSH_HEIGHT
    KEYPOINT_ALIASES = {"drawer_cabinet": {"handle": HANDLE_ALIASES}, "banana": {"grasp": ("grasp", "top")}}
    DERIVED_KEYPOINTS = {"drawer_cabinet": ("handle_open", "front_closed", "above_inside"), "banana": ()}

    def __init__(self, *args, robot_uids: str = "kinova_gen3", drawer_target: float = 0.15, handle_x: float = 0.69,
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
                     reward=reward_grasp_handle,
                     success=lambda e: e.handle_grasped_at_handle(), budget=170,
                     doc="the fingers closed on the drawer's handle, holding the drawer"),
            TaskStep("open_drawer", "drawer_cabinet", "handle_open", "closed", frame="grasp_handle",
                     offset=((0.0, 0.0, -self.drawer_target), IDENTITY),
                     reward=reward_open_drawer, success=lambda e: e.drawer_opening >= e.drawer_target - 0.01,
                     budget=80, doc="the drawer pulled open to drawer_target (within 1 cm)"),
            TaskStep("grasp_banana", "banana", "grasp", "open_then_close", orient="top_down_across",
                     reward=reward_grasp_banana,
                     success=lambda e: e.grasped(e.banana), budget=170,
                     doc="the banana held in the gripper"),
            TaskStep("place_banana", "drawer_cabinet", "above_inside", "release", frame="open_drawer",
                     offset=((0.0, 0.067, 0.105), _DOWN_QUARTER_IN_GRASP),
                     reward=reward_place_banana,
                     success=lambda e: e.banana_in_drawer & ~e.grasped(e.banana), budget=130,
                     doc="the banana let go inside the drawer's tray"),
            TaskStep("close_drawer", "drawer_cabinet", "front_closed", "closed", frame="grasp_handle",
                     offset=((0.0, PUSH_HEIGHT, 0.03), _DOWN_IN_GRASP),
                     reward=reward_close_drawer, success=lambda e: e.drawer_opening < 0.01, budget=160,
                     motion=push_motion, doc="the drawer pushed shut (opening below 1 cm)"),
        )

    # ------------------------------------------------------------------ scene
    def _load_task_scene(self, options: dict):

        build_tabletop(self.scene)
        self.cabinet = build_asset(self.scene, self.package_dirs["drawer_cabinet"], name="drawer_cabinet",
                                   initial_pose=sapien.Pose([0.6, 0.0, 0.0]))
        self.banana = build_asset(self.scene, self.package_dirs["banana"], name="banana",
                                  initial_pose=sapien.Pose([0.45, -0.33, 0.002]))
        self.objects = {"drawer_cabinet": self.cabinet, "banana": self.banana}
        dm = self.drawer_model
        self.drawer_link = self.cabinet.links_map[dm.link_name]
        self._drawer_qidx = self.cabinet.active_joints_map[dm.joint_name].active_index[0]
        self._surface = {
            "drawer": torch.as_tensor(surface_points(self.packages["drawer_cabinet"], dm.link_name), device=self.device),
            "banana": torch.as_tensor(surface_points(self.packages["banana"]), device=self.device)}

    def _place(self, env_idx: torch.Tensor, rng) -> None:
        b = len(env_idx)
        jx, jy, jyaw = self.placement_jitter
        # the cabinet placed by its handle (drawer closed): handle_x in front of the base
        h = self.drawer_model.handle_in_root
        cab = np.stack([self.handle_x - h[0] + rng.uniform(-jx, jx), -h[1] + rng.uniform(-jy, jy), np.zeros(b)], -1)
        cab_yaw = rng.uniform(-jyaw, jyaw)
        ban = np.stack([0.5 + rng.uniform(-2 * jx, 2 * jx), -0.33 + rng.uniform(-jy, jy), np.full(b, 0.002)], -1)
        ban_yaw = rng.uniform(-3 * jyaw, 3 * jyaw)
        f32 = dict(dtype=torch.float32)
        self.cabinet.set_pose(Pose.create_from_pq(p=torch.as_tensor(cab, **f32), q=yaw_quat(torch.as_tensor(cab_yaw, **f32))))
        self.cabinet.set_qpos(torch.zeros(b, self.cabinet.max_dof))
        self.cabinet.set_qvel(torch.zeros(b, self.cabinet.max_dof))
        self.banana.set_pose(Pose.create_from_pq(p=torch.as_tensor(ban, **f32), q=yaw_quat(torch.as_tensor(ban_yaw, **f32))))
        self.banana.set_linear_velocity(torch.zeros(b, 3))
        self.banana.set_angular_velocity(torch.zeros(b, 3))
        self.placements = {"cabinet_pos": cab, "cabinet_yaw": cab_yaw, "banana_pos": ban, "banana_yaw": ban_yaw}

    # ------------------------------------------------------------------ keypoints
    def _model_keypoints(self, obj: str) -> dict:
        return self.drawer_model.keypoints if obj == "drawer_cabinet" else {}

    def derived_keypoint(self, obj: str, name: str):
        """``handle_open`` (the handle when the drawer is open by ``drawer_target``),
        ``front_closed`` (the drawer's front face where it is when closed, ``PUSH_HEIGHT`` above
        the handle, the TCP pointing down to push with the closed fingers), ``above_inside`` (10 cm
        above the drawer's ``inside`` keypoint moved to the middle of the tray's part out of the
        carcass at the target opening, turned a quarter about the vertical so that a banana held
        across the fingers lies along the drawer's width). Ground truth, from the drawer's joint."""
        base = {"handle_open": "handle", "front_closed": "handle", "above_inside": "inside"}[name]
        p, q = self.keypoint_pose(obj, base)
        up = torch.tensor([0.0, 0.0, 1.0], device=p.device)
        axis_w = self._drawer_axis_world()
        if name == "above_inside":
            dm = self.drawer_model
            shift = dm.body_front - self.drawer_target / 2 - float(dm.keypoints["inside"][1] @ dm.axis)
            quarter = torch.tensor([[np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)]], device=q.device, dtype=q.dtype)
            return p + axis_w * shift + 0.10 * up, quat_mul(q, quarter.expand_as(q))
        if name == "handle_open":
            return p + axis_w * (self.drawer_target - self.drawer_opening)[:, None], q
        _, q_down = self.keypoint_pose(obj, "inside")
        face = p - axis_w * (self.drawer_opening[:, None] + self.drawer_model.handle_depth)
        return face + PUSH_HEIGHT * up, q_down

    # ------------------------------------------------------------------ state
    def tcp_to_surface(self, which: str) -> torch.Tensor:
        """[N] m from the TCP to the nearest point of the drawer's moving link or the banana."""
        entity = self.drawer_link if which == "drawer" else self.banana
        return self._memoised(("surface", which), lambda: distance_to_points(
            self.agent.tcp_pose.p, entity.pose.to_transformation_matrix(), self._surface[which]))

    def handle_grasped_at_handle(self) -> torch.Tensor:
        """The judge's grasp_handle: the drawer held, the TCP within 1.5 cm of the handle's bar
        (the segment through the handle keypoint across the front; anywhere along the bar is a
        grasp of the handle)."""
        p, _ = self.keypoint_pose("drawer_cabinet", "handle")
        rot = self.drawer_link.pose.to_transformation_matrix()[:, :3, :3]
        bar = rot @ torch.as_tensor(self.drawer_model.bar_axis, dtype=torch.float32, device=self.device)
        d = self.agent.tcp_pose.p - p
        along = (d * bar).sum(-1, keepdim=True).clamp(-self.drawer_model.bar_half_length, self.drawer_model.bar_half_length)
        off_bar = torch.linalg.norm(d - along * bar, dim=-1)
        return (off_bar <= 0.015) & self.grasped(self.drawer_link)

    def _banana_in_tray_frame(self) -> torch.Tensor:
        def f():
            p, _ = self.keypoint_pose("banana", "grasp")  # on the banana's centre line
            return (self.drawer_link.pose.inv() * Pose.create_from_pq(p=p)).p

        return self._memoised("banana_in_tray", f).clone()

    def _tray_box(self):
        dm = self.drawer_model
        return (torch.as_tensor(dm.tray_lo, dtype=torch.float32, device=self.device),
                torch.as_tensor(dm.tray_hi, dtype=torch.float32, device=self.device))

    @property
    def banana_in_drawer(self) -> torch.Tensor:
        p = self._banana_in_tray_frame()
        lo, hi = self._tray_box()
        return ((p >= lo) & (p <= hi)).all(-1)

    def banana_to_tray(self) -> torch.Tensor:
        """[N] m from the banana's centre line to the tray's box (0 inside)."""
        return distance_to_box(self._banana_in_tray_frame(), *self._tray_box())

    # ------------------------------------------------------------------ task
    def _evaluate_task(self) -> dict[str, torch.Tensor]:
        opening = self.drawer_opening
        in_drawer = self.banana_in_drawer
        success = in_drawer & (opening < 0.01) & ~self.grasped(self.banana)
        return {"success": success, "drawer_opening": opening, "banana_in_drawer": in_drawer}

    def _task_obs(self) -> dict[str, torch.Tensor]:
        hp, hq = self.keypoint_pose("drawer_cabinet", "handle")
        return dict(drawer_opening=self.drawer_opening[:, None], banana_pose=self.banana.pose.raw_pose,
                    handle_pose=torch.cat([hp, hq], -1))

"""RoboSeek-Barbecue-v1 (Kinova Gen3): pick up the basting brush, brush "oil" on the skewers (the
paper's "Barbecue": "brush oil on the skewers with a brush"; tasks.md, 4.5).

The oil is a coverage map, measured, not painted pixels (:func:`~roboseek_ms.tasks.predicates.under_face`):
each stick's food section is split into 1 cm bins along it, and a bin is oiled once the bristles'
bottom face lies over it in xy within ``OIL_ABOVE`` above the food's top. The stroke is a tool
step: the held brush's bristles (measured in the TCP frame once the grasp closed) go from the
food section's near end to its far end a few millimetres over it, in passes across the sticks
(:func:`stroke_motion`).
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import sapien
import torch
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.pose import Pose

from roboseek_ms.rewardgen.runtime import Quantity, state_reward
from roboseek_ms.tasks.assets import build_asset
from roboseek_ms.tasks.base import RoboSeekTaskEnv, TaskSpec
from roboseek_ms.tasks.motion import CLOSED, OPEN, Waypoint, line, step_motion, stroke
from roboseek_ms.tasks.objects import surface_points
from roboseek_ms.tasks.predicates import coverage, segment_bins, under_face, upright
from roboseek_ms.tasks.rewards import TCP_POS, distance_to_points
from roboseek_ms.tasks.scene import build_tabletop
from roboseek_ms.tasks.steps import TaskStep
from roboseek_ms.utils.geometry import quat_to_matrix, yaw_quat

ENV_ID = "RoboSeek-Barbecue-v1"
SPEC = TaskSpec(ENV_ID, objects=("basting_brush", "grill", "skewers"), robots=("kinova_gen3",))
GRILL_AT, GRILL_JITTER, GRILL_YAW = (0.55, 0.0), (0.03, 0.03), 0.05
"""m, m (uniform in x and in y), rad (uniform): the grill's placement (tasks.md, 4.5: yaw +-0.1;
halved here and for the skewers, since the stroke runs along the world's x: +-0.1 rad in all
moves a pass 5 mm off a stick over half the food section)."""
SKEWERS_JITTER, SKEWERS_YAW = (0.02, 0.03), 0.05  # on the rack, about the grill's centre
BRUSH_AT, BRUSH_JITTER, BRUSH_YAW = (0.36, -0.34), 0.03, 0.25
"""m, m, rad: the brush, its head away from the robot (tasks.md, 4.5, puts it at (0.40, -0.30) and the
grill +-5 cm in y: the open fingers then met the grill's side wall on the way to the grasp, seed 0)."""
BIN = 0.01  # m: the coverage bins' length along a stick
OIL_ABOVE, OIL_BELOW = 0.005, 0.002
"""m: a bin is oiled while the bristles' face lies at most this far over the food's top (and at
most ``OIL_BELOW`` into it: the rigid bristles meet the food there)."""
COVERED, MAX_MOVED = 0.7, 0.02  # brush_skewers' and the task's thresholds: coverage, skewer displacement (m)
MOVED_FREE = 0.01  # m the skewers may move before the reward pays for it
GRASP_RADIUS = 0.03  # m: grasp_brush done when the brush is held with the TCP this close to its grasp point
PUT_BACK, PUT_BACK_TILT = 0.05, 0.2  # m, rad: place_brush done with the brush let go this close to where it lay, flat
LIFTED = 0.05  # m: ... once it has been this high (the brush lying where it lay at reset is not put back)

HOVER = 0.003
"""m: the bristles' face this far over the perceived food top during the stroke (tasks.md, 4.5:
the rigid bristles have no compliance, so the stroke hovers rather than presses; CEM refines the
perceived point, the height with it)."""
HALF_STROKE = 0.05
"""m: the bristles' point goes this far either side of the perceived middle of the food section
along x (the face, 3.5-4.5 cm long, covers 7 cm either side: the library's food sections are
7.4-11.6 cm long)."""
PASSES = (-0.027, -0.009, 0.009, 0.027)
"""m across the sticks (world y) of the four passes about the perceived middle: two sticks 3.4-3.8
cm apart lie 0.8-1.0 cm from the inner two, three sticks 0.7-0.9 cm from the middle pass pair's
lines and the outer two; the face is 3.1-4.2 cm wide."""
LIFT = 0.2
"""m straight up with the brush before it is carried (its head then clears the grill's wall and
the skewers on the way over)."""
STROKE_PIECE, STROKE_TOL = 0.01, 0.004
"""m: the stroke goes in pieces of 1 cm, each reached within 4 mm (at 2 cm and 6 mm the hand ran
2.5 mm high on the passes toward +x and as low on those back: seed 1, the face 2 to 7 mm over the
food against the 5 mm the oil allows)."""
DESCEND = 0.05  # m: the brush comes over the first pass's start this much higher, then down onto it
HEAD_DEPTH = 0.0085
"""m: the tool point (the bristles' top, what the camera sees of them) lies this far over the face
that strokes (the task designer's knowledge of a basting brush; the library's head is 6-11 mm
thick, 8.5 at its middle)."""
NOMINAL_BRISTLES = (0.0185, 0.07)
"""m: where the bristles' point is from the TCP when no tool point was measured, or the measured
one lies further than ``TOOL_REACH``: this far down (the TCP's z) and ahead along the brush (the
TCP's x), the library brush held at its grasp."""
TOOL_REACH = 0.25  # m: a measured tool point further than this from the TCP is not on the held brush


CLEAR_Z = 0.25
"""m: grasp_brush first goes level to over the brush at this height (the rest pose holds the hand
over the grill: the reacher's own way down from it, with no step before to plan a path from, ran
the open fingers into the grill's side wall; seeds 0-2)."""


def grasp_motion(pos: torch.Tensor, quat: torch.Tensor, memory: dict) -> list[Waypoint]:
    """grasp_brush's waypoints: over the grasp at ``CLEAR_Z``, then the open-then-close default
    (:func:`~roboseek_ms.tasks.motion.step_motion`: down to the back-off point, in, close)."""
    above = pos.clone()
    above[:, 2] = torch.clamp(above[:, 2], min=CLEAR_Z)
    default = SimpleNamespace(motion=None, gripper="open_then_close")
    return [Waypoint(above, quat, OPEN, 0.03, 80), *step_motion(default, pos, quat, memory)]


def lift_transition(previous, tcp_p, tcp_q, pos, quat, memory) -> list[Waypoint]:
    """brush_skewers' transition from the grasp: the brush lifted ``LIFT`` straight up, fingers
    closed, in pieces (off the table before it turns toward the grill)."""
    up = torch.zeros_like(tcp_p)
    up[:, 2] = LIFT
    return [Waypoint(tcp_p, tcp_q, CLOSED, hold=4), *line(tcp_p, tcp_p + up, tcp_q, CLOSED, 0.05, tol=0.015)]


def stroke_geometry(pos: torch.Tensor, quat: torch.Tensor, memory: dict):
    """(TCP start [N, 3], TCP end [N, 3], across [N, 3], hand quat [N, 4]) of the stroke for the
    perceived middle ``pos`` of the food section's top, the hand held at ``quat`` (the step's
    keypoint orientation: pointing down, the TCP's x along the world's x, so the brush held along
    the TCP's x lies along the sticks): the bristles' point (the tool point the grasp measured,
    else ``NOMINAL_BRISTLES``) ``HEAD_DEPTH`` + ``HOVER`` over the food, so that the face hovers
    ``HOVER`` over it, ``HALF_STROKE`` either side along x."""
    g = memory.get("grasp_brush")
    if g is None:
        raise KeyError("brush_skewers acts with the brush grasped by grasp_brush: no grasp_brush in the episode's memory")
    R = quat_to_matrix(quat.to(pos))
    tool = torch.tensor([0.0, 0.0, 0.0], dtype=pos.dtype).expand(len(pos), 3).clone()
    tool[:, 0], tool[:, 2] = NOMINAL_BRISTLES[1], NOMINAL_BRISTLES[0]
    if g.tool_offset is not None:  # measured, where it lies within the brush's length of the TCP
        measured = g.tool_offset.to(pos)
        near = torch.linalg.norm(measured, dim=-1, keepdim=True) <= TOOL_REACH
        tool = torch.where(near, measured, tool)
    rel = (R @ tool[..., None])[..., 0]  # the bristles from the TCP, the hand held at quat
    along = torch.zeros_like(pos)
    along[:, 0] = 1.0
    across = torch.zeros_like(pos)
    across[:, 1] = 1.0
    mid = pos.clone()
    mid[:, 2] += HEAD_DEPTH + HOVER
    return mid - HALF_STROKE * along - rel, mid + HALF_STROKE * along - rel, across, quat.to(pos)


def stroke_motion(pos: torch.Tensor, quat: torch.Tensor, memory: dict) -> list[Waypoint]:
    """brush_skewers' waypoints (:func:`stroke_geometry`): over the first pass's start ``DESCEND``
    higher, down onto it, the passes back and forth along the food (:func:`stroke`), and up."""
    start, end, across, q = stroke_geometry(pos, quat, memory)
    first = start + PASSES[0] * across
    above = first.clone()
    above[:, 2] += DESCEND
    w = [Waypoint(above, q, CLOSED, 0.015, 80), *line(above, first, q, CLOSED, 0.02, tol=0.006)]
    w += stroke(start, end, across, PASSES, q, piece=STROKE_PIECE, tol=STROKE_TOL)
    up = w[-1].pos.clone()
    up[:, 2] += DESCEND
    return w + [Waypoint(up, q, CLOSED, 0.02, 20)]


# ------------------------------------------------------------------ reward state
REWARD_STATE = (
    Quantity("grasped", "[N]", "bool", "the gripper holds the brush", read=lambda e, _: e.grasped(e.brush)),
    Quantity("tcp_to_surface", "[N]", "m", "from the TCP (between the fingertips) to the nearest point of the "
             "brush's surface", read=lambda e, _: e.tcp_to_brush()),
    Quantity("coverage", "[N]", "fraction", "the share of the skewers' food bins the bristles have oiled so far",
             read=lambda e, _: e.coverage()),
    Quantity("skewers_moved", "[N]", "m", "how far the skewers have moved from where the episode put them",
             read=lambda e, _: e.skewers_moved()),
    Quantity("brush_from_start", "[N]", "m", "how far the brush is from where the episode laid it on the table",
             read=lambda e, _: e.brush_from_start()),
    TCP_POS,
)
"""What a reward of Barbecue may read (:mod:`roboseek_ms.rewardgen.runtime`)."""


@state_reward(REWARD_STATE)
def reward_grasp_brush(s):
    """Held, plus a kernel of the fingers' distance to the brush."""
    return s.grasped.float() + 0.5 * (1 - torch.tanh(s.tcp_to_surface / 0.05))


@state_reward(REWARD_STATE)
def reward_brush_skewers(s):
    """The coverage, less 5 per metre the skewers moved beyond a centimetre (tasks.md, 4.5)."""
    return s.coverage - 5.0 * (s.skewers_moved - MOVED_FREE).clamp(min=0.0)


def _footprint(pts: np.ndarray, lo_z: float, tol: float = 0.0015):
    """The xy rectangle (x0, x1, y0, y1) of the points within ``tol`` of ``lo_z``."""
    low = pts[pts[:, 2] <= lo_z + tol]
    return low[:, 0].min(), low[:, 0].max(), low[:, 1].min(), low[:, 1].max()


def bristle_face(pkg: dict) -> np.ndarray:
    """[4, 3] the corners of the bristles' bottom face in the brush's link frame, in order: the
    library's ``bristle_face``, else (a reconstructed package) the footprint of the surface's lowest
    points on the +x quarter of its length (the head; the library's brush lies along x)."""
    if "bristle_face" in pkg:
        return np.asarray(pkg["bristle_face"], dtype=np.float32)
    pts = surface_points(pkg).astype(float)
    x_lo, x_hi = pts[:, 0].min(), pts[:, 0].max()
    head = pts[pts[:, 0] >= x_hi - 0.25 * (x_hi - x_lo)]
    z = head[:, 2].min()
    x0, x1, y0, y1 = _footprint(head, z)
    return np.asarray([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], dtype=np.float32)


def food_bins(pkg: dict, length: float = BIN) -> np.ndarray:
    """[B, 3] the coverage bins' centres on the food's top in the skewers' link frame: the
    surface's points within 3 mm of its top, split into sticks where they leave a gap of over 5 mm
    across (y), each stick's food section (its top points' x extent) in bins of at most ``length``."""
    pts = surface_points(pkg, n=8192).astype(float)
    top = pts[pts[:, 2] >= pts[:, 2].max() - 0.003]
    order = np.argsort(top[:, 1])
    ys = top[order, 1]
    cuts = np.flatnonzero(np.diff(ys) > 0.005) + 1
    x0, x1, yc, zc = [], [], [], []
    for grp in np.split(order, cuts):
        t = top[grp]
        x0.append(t[:, 0].min())
        x1.append(t[:, 0].max())
        yc.append(float(np.median(t[:, 1])))
        zc.append(t[:, 2].max())
    return segment_bins(x0, x1, yc, zc, length).numpy()


@state_reward(REWARD_STATE)
def reward_place_brush(s):
    """Let go, less the brush's distance from where it lay (capped at 30 cm)."""
    return (~s.grasped).float() - s.brush_from_start.clamp(max=0.3)


@register_env(ENV_ID, max_episode_steps=1000)
class BarbecueEnv(RoboSeekTaskEnv):
    """
    **Task description:** the Kinova Gen3 picks up the basting brush from the table by its handle
    and brushes oil on the skewers lying across the grill's rack.

    **Steps** (``task_steps``, in order): ``grasp_brush`` (perceived: the brush's ``grasp`` on its
    raised handle, top-down, the fingers closing across the handle), ``brush_skewers`` (perceived:
    the middle of the food section's top, ``food_top``; a tool step: the brush's ``bristles``,
    measured in the hand once the grasp closed, go ``HOVER`` over the food from ``HALF_STROKE``
    before the middle to as far past it, in ``PASSES`` across the sticks, back and forth), and with
    ``place_brush=True`` ``place_brush`` (derived: the brush put back where the grasp closed, in
    that TCP frame, and let go).

    **Randomizations:** the grill's x/y/yaw (``GRILL_JITTER``, ``GRILL_YAW`` about ``GRILL_AT``),
    the skewers' x/y/yaw on its rack, the brush's x/y/yaw (about ``BRUSH_AT``), the robot's rest
    pose plus small joint noise. Proxy-real also draws the objects' and the robot's physics per
    episode.

    **Success conditions:** at least ``COVERED`` of the food's 1 cm bins oiled (the bristles' face
    over a bin within ``OIL_ABOVE`` of the food's top, at some time in the episode), the skewers
    moved at most ``MAX_MOVED`` and still over the rack, the brush held (with ``place_brush``: let go
    within ``PUT_BACK`` of where it lay, flat on the table).

    **Observations:** agent state, ``tcp_pose``, ``step_index`` and the ground-truth ``brush_pose``,
    ``skewers_pose`` and ``coverage`` (for training and tests; a method in proxy-real sees none).
    """

    SPEC = SPEC
    REWARD_STATE = REWARD_STATE
    SUPPORTED_ROBOTS = list(SPEC.robots)
    TASK_CAMERA = ([0.95, -0.15, 0.85], [0.45, -0.12, 0.05])
    """Across the table, facing the robot: from beside the robot (the other tasks' side) the arm, once
    it held the brush, stood between the camera and the skewers, and brush_skewers' keypoint was
    perceived on the arm (the planner, 10 of 10 proxy-real trials, 54 cm off)."""
    RENDER_CAMERA = ([0.1, -0.95, 0.7], [0.5, -0.1, 0.08])
    DERIVED_KEYPOINTS = {"basting_brush": ("rest",), "grill": (), "skewers": ("food_top",)}
    KEYPOINT_ALIASES = {"basting_brush": {"grasp": ("grasp", "center")}, "grill": {"rack": ("rack", "top")},
                        "skewers": {"food_top": ("food_top", "center_top")}}
    """A reconstructed package has ``top`` and ``center`` only: a method that registers one reads the
    brush's grasp at its ``center``; its ``bristles`` the task finds on the package's surface
    (:meth:`_model_keypoints`); the skewers' ``food_top`` (derived from the task's bins, which a
    method cannot read) at the registered surface's ``center_top``, the top over the centre of mass
    (``perception/registration.py``): the food is nearly all of the skewers' volume, so that is the
    food section's middle. The ground truth is the derived keypoint, looked up first."""

    def __init__(self, *args, robot_uids: str = "kinova_gen3", place_brush: bool = False, **kwargs):
        if not isinstance(place_brush, bool):
            raise ValueError(f"{ENV_ID}: place_brush must be True or False, got {place_brush!r}")
        self.place_brush = place_brush
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    def _make_steps(self) -> tuple[TaskStep, ...]:
        steps = (
            TaskStep("grasp_brush", "basting_brush", "grasp", "open_then_close", orient="top_down_across",
                     motion=grasp_motion, reward=reward_grasp_brush, success=lambda e: e.brush_grasped(), budget=170,
                     doc="the fingers closed across the brush's handle, holding it"),
            TaskStep("brush_skewers", "skewers", "food_top", "closed", tool=("basting_brush", "bristles"),
                     motion=stroke_motion, transition=lift_transition, reward=reward_brush_skewers, budget=400,
                     success=lambda e: skewers_brushed(e),
                     doc=f"at least {COVERED:.0%} of the food on the skewers oiled by the bristles, the skewers "
                         f"moved at most {MAX_MOVED * 100:.0f} cm and still on the rack"),
        )
        if not self.place_brush:
            return steps
        return steps + (
            TaskStep("place_brush", "basting_brush", "rest", "release", frame="grasp_brush",
                     offset=((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)), reward=reward_place_brush,
                     success=lambda e: e.brush_put_back(), budget=130,
                     doc=f"the brush let go on the table within {PUT_BACK * 100:.0f} cm of where it lay"),
        )

    # ------------------------------------------------------------------ scene
    def _load_task_scene(self, options: dict):
        build_tabletop(self.scene)
        pose = sapien.Pose([*GRILL_AT, 0.0])
        self.grill = build_asset(self.scene, self.package_dirs["grill"], name="grill", initial_pose=pose,
                                 body_type="kinematic")
        self.skewers = build_asset(self.scene, self.package_dirs["skewers"], name="skewers",
                                   initial_pose=sapien.Pose([*GRILL_AT, 0.2]))
        self.brush = build_asset(self.scene, self.package_dirs["basting_brush"], name="basting_brush",
                                 initial_pose=sapien.Pose([*BRUSH_AT, 0.001]))
        self.objects = {"basting_brush": self.brush, "grill": self.grill, "skewers": self.skewers}
        dev = self.device
        grill_pts = surface_points(self.packages["grill"])
        lo, hi = grill_pts.min(0), grill_pts.max(0)
        self.rack_lo, self.rack_hi = lo[:2].tolist(), hi[:2].tolist()  # the rack's footprint, grill frame
        self.rack_top = float(hi[2])  # the rack's top over the grill's foot
        self.bins = torch.as_tensor(food_bins(self.packages["skewers"]), device=dev)  # [B, 3] skewers frame
        self.face = torch.as_tensor(bristle_face(self.packages["basting_brush"]), device=dev)  # [4, 3] brush frame
        self._brush_surface = torch.as_tensor(surface_points(self.packages["basting_brush"]), device=dev)
        self.oiled = torch.zeros(self.num_envs, len(self.bins), dtype=torch.bool, device=dev)
        self.skewers_start = torch.zeros(self.num_envs, 3, device=dev)
        self.brush_start = torch.zeros(self.num_envs, 7, device=dev)  # where the brush lay (p, q)
        self.lifted = torch.zeros(self.num_envs, dtype=torch.bool, device=dev)  # the brush was ever LIFTED up

    def _place(self, env_idx: torch.Tensor, rng) -> None:
        b = len(env_idx)
        f32 = dict(dtype=torch.float32)

        def put(entity, p, yaw):
            entity.set_pose(Pose.create_from_pq(p=torch.as_tensor(p, **f32), q=yaw_quat(torch.as_tensor(yaw, **f32))))
            if entity is not self.grill:
                entity.set_linear_velocity(torch.zeros(b, 3))
                entity.set_angular_velocity(torch.zeros(b, 3))

        gx, gy = GRILL_JITTER
        g = np.stack([GRILL_AT[0] + rng.uniform(-gx, gx), GRILL_AT[1] + rng.uniform(-gy, gy), np.zeros(b)], -1)
        g_yaw = np.asarray(rng.uniform(-GRILL_YAW, GRILL_YAW)).reshape(b)
        sx, sy = SKEWERS_JITTER
        off = np.stack([rng.uniform(-sx, sx), rng.uniform(-sy, sy)], -1).reshape(b, 2)
        c, s = np.cos(g_yaw), np.sin(g_yaw)
        sk = np.stack([g[:, 0] + c * off[:, 0] - s * off[:, 1], g[:, 1] + s * off[:, 0] + c * off[:, 1],
                       np.full(b, self.rack_top + 5e-4)], -1)
        sk_yaw = g_yaw + np.asarray(rng.uniform(-SKEWERS_YAW, SKEWERS_YAW)).reshape(b)
        br = np.stack([BRUSH_AT[0] + rng.uniform(-BRUSH_JITTER, BRUSH_JITTER),
                       BRUSH_AT[1] + rng.uniform(-BRUSH_JITTER, BRUSH_JITTER), np.full(b, 0.001)], -1).reshape(b, 3)
        br_yaw = np.asarray(rng.uniform(-BRUSH_YAW, BRUSH_YAW)).reshape(b)
        put(self.grill, g.reshape(b, 3), g_yaw)
        put(self.skewers, sk, sk_yaw)
        put(self.brush, br, br_yaw)
        idx = torch.as_tensor(env_idx, device=self.device)
        self.oiled[idx] = False
        self.skewers_start[idx] = torch.as_tensor(sk, **f32).to(self.device)
        self.brush_start[idx] = self.brush.pose.raw_pose[idx].to(self.device)
        self.lifted[idx] = False
        self.placements = {"grill_pos": g, "grill_yaw": g_yaw, "skewers_pos": sk, "skewers_yaw": sk_yaw,
                           "brush_pos": br, "brush_yaw": br_yaw}

    # ------------------------------------------------------------------ keypoints
    @classmethod
    def package_keypoints(cls, obj: str, pkg: dict) -> dict:
        """A brush package without ``bristles`` (a reconstruction) gets them on its surface: the
        highest surface point within 5 mm (xy) of the bristles' face's middle."""
        if obj != "basting_brush" or "bristles" in pkg["keypoints"]:
            return {}
        pts = surface_points(pkg).astype(float)
        mid = bristle_face(pkg).astype(float).mean(0)
        near = pts[np.linalg.norm(pts[:, :2] - mid[:2], axis=1) <= 0.005]
        top = float(near[:, 2].max()) if len(near) else float(mid[2]) + HEAD_DEPTH
        return {"bristles": (pkg["links"][0]["name"], np.array([mid[0], mid[1], top]), np.array([0.0, 1.0, 0.0, 0.0]))}

    def derived_keypoint(self, obj: str, name: str):
        """``food_top``: the middle of the food section's top (the mean of the coverage bins), the
        orientation pointing down (the TCP's x along the world's x: the stroke's); ``rest``: the
        brush's grasp where the episode laid it (where place_brush puts it back)."""
        if obj == "basting_brush" and name == "rest":
            _, gp, gq = self._package_keypoint("basting_brush", "grasp")
            kp = Pose.create_from_pq(p=torch.as_tensor(gp, dtype=torch.float32, device=self.device)[None],
                                     q=torch.as_tensor(gq, dtype=torch.float32, device=self.device)[None])
            pose = Pose.create(self.brush_start) * kp
            return pose.p, pose.q
        if obj == "skewers" and name == "food_top":
            p = self.bin_points().mean(1)
            q = torch.tensor([[0.0, 1.0, 0.0, 0.0]], device=self.device).expand(len(p), 4)
            return p, q.clone()
        raise KeyError(f"{ENV_ID}: no derived keypoint {name!r} of {obj!r}; valid: {self.DERIVED_KEYPOINTS.get(obj, ())}")

    # ------------------------------------------------------------------ state
    def bin_points(self) -> torch.Tensor:
        """[N, B, 3] the coverage bins' centres on the food's top, world."""
        T = self.skewers.pose.to_transformation_matrix()
        return self.bins[None] @ T[:, :3, :3].transpose(-1, -2) + T[:, None, :3, 3]

    def face_points(self) -> torch.Tensor:
        """[N, 4, 3] the bristles' bottom face, world."""
        T = self.brush.pose.to_transformation_matrix()
        return self.face[None] @ T[:, :3, :3].transpose(-1, -2) + T[:, None, :3, 3]

    def update_oil(self) -> None:
        """Or the bins the bristles' face is over now into ``oiled`` (every evaluation: the coverage
        is what the stroke has done so far)."""
        self.oiled |= under_face(self.bin_points(), self.face_points(), OIL_ABOVE, OIL_BELOW)

    def coverage(self) -> torch.Tensor:
        return coverage(self.oiled)

    def brush_from_start(self) -> torch.Tensor:
        return torch.linalg.norm(self.brush.pose.p - self.brush_start[:, :3], dim=-1)

    def brush_put_back(self) -> torch.Tensor:
        """The judge's place_brush: the brush, once lifted ``LIFTED`` up in the episode, let go within
        ``PUT_BACK`` of where it lay, within ``PUT_BACK_TILT`` of flat, on the table (its frame's
        foot within 1 cm of the table top)."""
        self.lifted |= self.brush.pose.p[:, 2] > LIFTED
        flat = upright(self.brush.pose.q, PUT_BACK_TILT)
        on_table = self.brush.pose.p[:, 2] < 0.01
        return self.lifted & ~self.grasped(self.brush) & (self.brush_from_start() <= PUT_BACK) & flat & on_table

    def skewers_moved(self) -> torch.Tensor:
        return torch.linalg.norm(self.skewers.pose.p - self.skewers_start, dim=-1)

    def skewers_on_rack(self) -> torch.Tensor:
        """[N] bool: the food's middle over the rack's footprint and no more than 1 cm under its top."""
        mid = self.bin_points().mean(1)
        g = self.grill.pose
        local = ((mid - g.p)[:, None] @ quat_to_matrix(g.q))[:, 0]
        lo = torch.tensor(self.rack_lo, device=self.device)
        hi = torch.tensor(self.rack_hi, device=self.device)
        return ((local[:, :2] > lo) & (local[:, :2] < hi)).all(-1) & (local[:, 2] > self.rack_top - 0.01)

    def tcp_to_brush(self) -> torch.Tensor:
        return self._memoised("tcp_to_brush", lambda: distance_to_points(
            self.agent.tcp_pose.p, self.brush.pose.to_transformation_matrix(), self._brush_surface)).clone()

    def brush_grasped(self) -> torch.Tensor:
        """The judge's grasp_brush: the brush held, the TCP within ``GRASP_RADIUS`` of its grasp."""
        gp, _ = self.keypoint_pose("basting_brush", "grasp")
        near = torch.linalg.norm(self.agent.tcp_pose.p - gp, dim=-1) <= GRASP_RADIUS
        return near & self.grasped(self.brush)

    def get_state_dict(self):
        """The base's, plus the coverage so far and the skewers' start (the displacement's origin)."""
        state = super().get_state_dict()
        state["task"]["oiled"] = self.oiled.float()
        state["task"]["skewers_start"] = self.skewers_start.clone()
        state["task"]["brush_start"] = self.brush_start.clone()
        state["task"]["lifted"] = self.lifted[:, None].float()
        return state

    def set_state_dict(self, state: dict, env_idx: torch.Tensor = None):
        task = state.get("task") or {}
        extra = {k: task[k] for k in ("oiled", "skewers_start", "brush_start", "lifted") if k in task}
        if extra:
            state = dict(state)
            state["task"] = {k: v for k, v in task.items() if k not in extra}
        super().set_state_dict(state, env_idx)
        for k, v in extra.items():
            t = torch.as_tensor(np.asarray(v), device=self.device)
            t = t[None] if t.ndim == 1 else t
            if k == "lifted":
                t = t.reshape(-1)
            setattr(self, k, t.bool() if k in ("oiled", "lifted") else t.float())

    # ------------------------------------------------------------------ task
    def _evaluate_task(self) -> dict[str, torch.Tensor]:
        self.update_oil()
        cov, moved = self.coverage(), self.skewers_moved()
        on_rack, held = self.skewers_on_rack(), self.grasped(self.brush)
        put_back = self.brush_put_back()  # every evaluation (it keeps whether the brush was lifted)
        done = put_back if self.place_brush else held
        success = (cov >= COVERED) & (moved <= MAX_MOVED) & on_rack & done
        return {"success": success, "coverage": cov, "skewers_moved": moved, "skewers_on_rack": on_rack,
                "brush_held": held}

    def _task_obs(self) -> dict[str, torch.Tensor]:
        return dict(brush_pose=self.brush.pose.raw_pose, skewers_pose=self.skewers.pose.raw_pose,
                    coverage=self.coverage()[:, None])


def skewers_brushed(env) -> torch.Tensor:
    """brush_skewers' predicate: ``COVERED`` of the bins oiled, the skewers moved at most
    ``MAX_MOVED`` and still over the rack."""
    env.update_oil()
    return (env.coverage() >= COVERED) & (env.skewers_moved() <= MAX_MOVED) & env.skewers_on_rack()

"""RoboSeek-DrawerPlacing-v1 (Kinova Gen3): open the drawer, place the banana inside, close it.

Two worlds (DESIGN.md, "Two worlds"): ``world="sim"`` (default) loads the asset packages given
in ``packages={"drawer_cabinet": dir, "banana": dir}`` (reconstructed ones; without them it falls
back to the ground-truth library with a logged warning); ``world="proxy-real"`` loads the
ground-truth library packages (written once into ``$ROBOSEEK_CACHE/library`` or
``~/.cache/roboseek_ms/library``) and has physics of its own (per-episode friction, mass and
damping scales), a one-step control delay and Gaussian noise on the extra observations; these
are recorded in ``world_params``.

Steps advance in ``evaluate`` (``step_index`` per env); ``compute_dense_reward`` is
``2 * step_index`` plus the current step's task-completion reward. ``set_drawer_opening`` and
``task_camera_images`` serve scripted states, perception and tests.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import numpy as np
import sapien
import torch
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import common, sapien_utils
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.pose import Pose
from mani_skill.utils.structs.types import SimConfig

from roboseek_ms.agents import ROBOT_UIDS
from roboseek_ms.agents.base import CONTROL_FREQ
from roboseek_ms.reconstruct.package import read_package
from roboseek_ms.tasks.assets import build_asset
from roboseek_ms.tasks.scene import build_tabletop, reset_robot_to_rest
from roboseek_ms.tasks.steps import StepsMixin, TaskStep

log = logging.getLogger(__name__)

ENV_ID = "RoboSeek-DrawerPlacing-v1"
WORLDS = ("sim", "proxy-real")
OBJECTS = ("drawer_cabinet", "banana")
DOWN_QUAT = (0.0, 1.0, 0.0, 0.0)
# package keypoints the task uses, and the names reconstructed packages give them
KEYPOINT_ALIASES = {"drawer_cabinet": {"handle": ("handle", "moving_front")}, "banana": {"grasp": ("grasp", "top")}}
# targets derived from package keypoints (see DrawerPlacingEnv.keypoint_pose)
DERIVED_KEYPOINTS = {"drawer_cabinet": ("handle_open", "front_closed", "above_inside"), "banana": ()}


def library_dir() -> Path:
    root = os.environ.get("ROBOSEEK_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "roboseek_ms")
    return Path(root) / "library"


def library_packages(seed: int = 0) -> dict[str, Path]:
    """The ground-truth packages of the task, written once into :func:`library_dir`."""
    from roboseek_ms.reconstruct.objects import write_library

    out = library_dir()
    paths = {c: out / f"{c}_{seed}" for c in OBJECTS}
    missing = []
    for c, p in paths.items():
        try:
            read_package(p)
        except Exception:
            missing.append(c)
    if missing:
        paths.update(write_library(out, seed=seed, categories=missing, overwrite=True))
    return paths


def _quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    w1, x1, y1, z1 = a.unbind(-1)
    w2, x2, y2, z2 = b.unbind(-1)
    return torch.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2], -1)


def _yaw_quat(yaw: np.ndarray) -> np.ndarray:
    return np.stack([np.cos(yaw / 2), np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2)], -1)


class _DrawerModel:
    """What the task needs of a drawer package, whatever its link and joint names: the prismatic
    joint, its moving link, the axis (moving link frame), the tray box (moving link frame) and the
    handle / inside keypoints."""

    def __init__(self, pkg: dict):
        import trimesh

        joints = [j for j in pkg.get("joints", []) if j["type"] == "prismatic"]
        if not joints:
            raise ValueError(f"{pkg['root']}: the drawer package has no prismatic joint")
        j = joints[0]
        self.joint_name, self.link_name, self.parent_name = j["name"], j["child"], j["parent"]
        axis = np.asarray(j["axis"], dtype=float)
        self.axis = axis / np.linalg.norm(axis)
        self.limits = tuple(map(float, j["limits"]))
        link = next(lk for lk in pkg["links"] if lk["name"] == self.link_name)
        parts = [trimesh.load(os.path.join(pkg["root"], rel), force="mesh").vertices for rel in link["collision_parts"]]
        # the tray: the moving link's parts without those that stick out at the front (the handle);
        # "front" is where the drawer moves to when it opens
        front = np.array([float((v @ self.axis).max()) for v in parts])
        body = np.concatenate([v for v, f in zip(parts, front) if f <= np.median(front) + 0.005])
        lo, hi = body.min(0), body.max(0)
        self.body_front = float((body @ self.axis).max())  # the front face, along the opening axis
        margin = 0.01
        self.tray_lo = lo + margin
        self.tray_hi = hi - margin
        self.tray_lo[2], self.tray_hi[2] = lo[2], hi[2] + 0.02
        kps = pkg["keypoints"]
        self.keypoints: dict[str, tuple[str, np.ndarray, np.ndarray]] = {}
        for name, kp in kps.items():
            quat = kp.get("orientation")
            if quat is None:  # a reconstructed package: positions only
                quat = self.handle_grasp_quat() if name in KEYPOINT_ALIASES["drawer_cabinet"]["handle"] else DOWN_QUAT
            self.keypoints[name] = (kp["link"], np.asarray(kp["position"], float), np.asarray(quat, float))
        # where the handle sits in the root (carcass) frame with the drawer closed
        hk = next((self.keypoints[n] for n in KEYPOINT_ALIASES["drawer_cabinet"]["handle"] if n in self.keypoints), None)
        self.handle_in_root = np.zeros(3)
        if hk is not None:
            self.handle_in_root = hk[1] + (np.asarray(j["origin"]["xyz"], float) if hk[0] == self.link_name else 0.0)
        # how far the handle stands out of the front face
        self.handle_depth = max(0.0, float(hk[1] @ self.axis) - self.body_front) if hk is not None else 0.0
        if "inside" not in self.keypoints:  # a reconstructed drawer: the tray's centre, 3 cm above its floor
            c = (lo + hi) / 2
            c[2] = lo[2] + 0.03
            self.keypoints["inside"] = (self.link_name, c, np.asarray(DOWN_QUAT))


    def handle_grasp_quat(self) -> tuple[float, float, float, float]:
        """The TCP orientation (moving link frame, wxyz) that grasps a handle from the front: the
        approach axis (TCP z) into the drawer, against the opening axis; the TCP's y up, so that
        the fingers close vertically around a horizontal handle (the library's own handle
        orientation for an axis along -x)."""
        z = -self.axis
        y = np.array([0.0, 0.0, 1.0]) - z[2] * z
        y /= np.linalg.norm(y)
        x = np.cross(y, z)
        from scipy.spatial.transform import Rotation

        qx, qy, qz, qw = Rotation.from_matrix(np.stack([x, y, z], -1)).as_quat()
        return (float(qw), float(qx), float(qy), float(qz))


@register_env(ENV_ID, max_episode_steps=1200)
class DrawerPlacingEnv(StepsMixin, BaseEnv):
    """
    **Task description:** the Kinova Gen3 opens the cabinet's drawer by its handle, picks the
    banana off the table, places it in the drawer and pushes the drawer shut.

    **Steps** (``task_steps``, in order): ``grasp_handle``, ``open_drawer``, ``grasp_banana``,
    ``place_banana``, ``close_drawer``; ``info["step_index"]`` is the current one per env (it
    advances when the current step's success predicate holds).

    **Randomizations:** the cabinet's x/y/yaw (its handle ``handle_x`` = 0.69 m in front of the
    base with the drawer closed, 0.54 m when open by 0.15 m; the drawer front faces the robot).
    The Gen3 reaches a horizontal grasp at the handle's height from about 0.42 m out, but nearer
    than about 0.5 m its elbow is at its limit and it can neither back away from the handle nor
    turn there (IK solved along short lines from the grasp), so the handle stays beyond that when
    the drawer is open.
    and the banana's x/y/yaw on the table beside it, from the env's episode RNG; the robot's rest
    pose plus small joint noise. Proxy-real also scales friction, masses and the drawer slide's
    damping and friction per episode (CPU simulator; on the GPU simulator they stay nominal and
    ``world_params["physics"]`` is empty).

    **Success conditions:** the banana inside the drawer's tray, released, and the drawer closed
    (opening < 1 cm).

    **Observations:** agent state, and ``tcp_pose``, ``drawer_opening``, ``banana_pose``,
    ``handle_pose`` (noisy in proxy-real), ``step_index``.
    """

    SUPPORTED_ROBOTS = ["kinova_gen3"]
    SUPPORTED_REWARD_MODES = ["dense", "normalized_dense", "sparse", "none"]
    STEP_BONUS = 2.0  # dense reward per completed step
    PUSH_HEIGHT = 0.05  # m above the handle where close_drawer pushes the front
    PUSH_PIECE = 0.04  # m: close_drawer's push goes along a line in pieces of at most this

    def __init__(self, *args, robot_uids: str = "kinova_gen3", world: str = "sim", packages: dict | None = None,
                 drawer_target: float = 0.15, obs_noise_std: float = 0.002, control_delay: int | None = None,
                 handle_x: float = 0.69, robot_init_qpos_noise: float = 0.02,
                 placement_jitter: tuple = (0.015, 0.03, 0.08),
                 task_camera_size: tuple[int, int] = (320, 240), **kwargs):
        if robot_uids != "kinova_gen3":
            valid = [r for r in ROBOT_UIDS if r == "kinova_gen3"]
            raise ValueError(f"{ENV_ID} is a Kinova Gen3 task: robot_uids must be one of {valid}, got {robot_uids!r}")
        if world not in WORLDS:
            raise ValueError(f"{ENV_ID}: unknown world {world!r}; valid: {list(WORLDS)}")
        self.world = world
        self.package_dirs = self._resolve_packages(world, packages)
        self.packages = {k: read_package(p) for k, p in self.package_dirs.items()}
        self.drawer_model = _DrawerModel(self.packages["drawer_cabinet"])
        self.drawer_target = float(min(drawer_target, self.drawer_model.limits[1]))
        self.robot_init_qpos_noise = float(robot_init_qpos_noise)
        self.placement_jitter = tuple(map(float, placement_jitter))
        self.handle_x = float(handle_x)
        self.task_camera_size = tuple(map(int, task_camera_size))
        proxy = world == "proxy-real"
        self.control_delay = int(control_delay if control_delay is not None else (1 if proxy else 0))
        if self.control_delay not in (0, 1):
            raise ValueError(f"control_delay must be 0 or 1 control steps, got {self.control_delay}")
        self.obs_noise_std = float(obs_noise_std) if proxy else 0.0
        self.world_params: dict[str, Any] = {
            "world": world, "packages": {k: str(v) for k, v in self.package_dirs.items()},
            "control_delay": self.control_delay, "obs_noise_std": self.obs_noise_std,
            "physics_ranges": ({"friction_scale": (0.8, 1.2), "banana_mass_scale": (0.8, 1.2),
                                "drawer_damping_scale": (0.7, 1.3), "drawer_friction_scale": (0.5, 1.5)}
                               if proxy else {}),
            "physics": {},
        }
        self._pending_action = None
        self._memo: dict | None = None
        self.task_steps = self._make_steps()
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    @staticmethod
    def _resolve_packages(world: str, packages: dict | None) -> dict[str, Path]:
        if packages:
            unknown = set(packages) - set(OBJECTS)
            if unknown:
                raise KeyError(f"{ENV_ID}: unknown package key(s) {sorted(unknown)}; valid: {list(OBJECTS)}")
        if world == "proxy-real":
            if packages:
                log.warning("%s: world='proxy-real' uses the ground-truth library; the given packages are ignored", ENV_ID)
            return library_packages()
        packages = dict(packages or {})
        missing = [c for c in OBJECTS if c not in packages]
        if missing:
            log.warning("%s: no reconstructed package for %s in the sim world; using the ground-truth library "
                        "(pass packages={'drawer_cabinet': dir, 'banana': dir})", ENV_ID, missing)
            lib = library_packages()
            packages.update({c: lib[c] for c in missing})
        return {c: Path(packages[c]) for c in OBJECTS}

    # ------------------------------------------------------------------ steps
    def _make_steps(self) -> tuple[TaskStep, ...]:
        return (
            TaskStep("grasp_handle", "drawer_cabinet", "handle", "open_then_close",
                     reward=lambda e: -e._dist_tcp("drawer_cabinet", "handle") + 0.5 * e._handle_grasped().float(),
                     success=lambda e: e._step_success_grasp_handle(), budget=170),
            TaskStep("open_drawer", "drawer_cabinet", "handle_open", "closed",
                     reward=lambda e: e.drawer_opening, success=lambda e: e.drawer_opening >= e.drawer_target - 0.01,
                     budget=80),
            TaskStep("grasp_banana", "banana", "grasp", "open_then_close",
                     reward=lambda e: -e._dist_tcp("banana", "grasp") + 0.5 * e._banana_grasped().float(),
                     success=lambda e: e._banana_grasped(), budget=170),
            TaskStep("place_banana", "drawer_cabinet", "above_inside", "release",
                     reward=lambda e: -e._banana_to_tray_dist() + 0.5 * e.banana_in_drawer.float(),
                     success=lambda e: e.banana_in_drawer & ~e._banana_grasped(), budget=130),
            TaskStep("close_drawer", "drawer_cabinet", "front_closed", "closed",
                     reward=lambda e: -e.drawer_opening, success=lambda e: e.drawer_opening < 0.01, budget=160,
                     motion=lambda e, p, q: e._push_motion(p, q)),
        )

    def _push_motion(self, pos: torch.Tensor, quat: torch.Tensor) -> list:
        """close_drawer's waypoints for a keypoint ``pos`` (the front where it is when closed):
        over the front where it is now and in front of it (robot side), down in front of it,
        then through the keypoint to a little past it (the carcass stops the drawer), fingers
        closed."""
        from roboseek_ms.execute.executor import CLOSED, Waypoint

        axis = self._drawer_axis_world().to(pos.device)
        up = torch.tensor([0.0, 0.0, 1.0], device=pos.device)
        face = pos + axis * self.drawer_opening[:, None].to(pos.device)
        start, end = face + 0.045 * axis, pos - 0.03 * axis
        # the push along a line, in pieces of at most PUSH_PIECE (a joint-space move to its far
        # end would lift the fingers off the front on the way)
        n = int(torch.ceil(torch.linalg.norm(end - start, dim=-1).max() / self.PUSH_PIECE).clamp(min=1))
        push = [Waypoint(start + (end - start) * (i / n), quat, CLOSED, 0.01, 25) for i in range(1, n)]
        return [Waypoint(face + 0.07 * axis + 0.08 * up, quat, CLOSED, 0.02, 50),
                Waypoint(start, quat, CLOSED, 0.01, 30), *push,
                Waypoint(end, quat, CLOSED, 0.005, 50)]

    # ------------------------------------------------------------------ configuration
    @property
    def _default_sim_config(self):
        return SimConfig(sim_freq=100, control_freq=CONTROL_FREQ)

    @property
    def _default_sensor_configs(self):
        w, h = self.task_camera_size
        pose = sapien_utils.look_at(eye=[0.05, -0.45, 0.8], target=[0.5, -0.12, 0.05])
        return [CameraConfig("task_camera", pose=pose, width=w, height=h, fov=1.0, near=0.01, far=5)]

    @property
    def _default_human_render_camera_configs(self):
        pose = sapien_utils.look_at(eye=[0.15, -1.05, 0.8], target=[0.5, -0.05, 0.1])
        return CameraConfig("render_camera", pose=pose, width=512, height=512, fov=1.0, near=0.01, far=20)

    # ------------------------------------------------------------------ scene
    def _load_agent(self, options: dict):
        super()._load_agent(options, sapien.Pose(p=[0, 0, 0]))

    def _load_scene(self, options: dict):
        build_tabletop(self.scene)
        self.cabinet = build_asset(self.scene, self.package_dirs["drawer_cabinet"], name="drawer_cabinet",
                                   initial_pose=sapien.Pose([0.6, 0.0, 0.0]))
        self.banana = build_asset(self.scene, self.package_dirs["banana"], name="banana",
                                  initial_pose=sapien.Pose([0.45, -0.33, 0.002]))
        self.objects = {"drawer_cabinet": self.cabinet, "banana": self.banana}
        dm = self.drawer_model
        self.drawer_link = self.cabinet.links_map[dm.link_name]
        self._drawer_qidx = self.cabinet.active_joints_map[dm.joint_name].active_index[0]
        self._nominal = None
        self.step_index = torch.zeros(self.num_envs, dtype=torch.long, device=self.device)

    def _package_keypoint(self, obj: str, name: str):
        """(link name, position, quat) of a package keypoint, through the aliases."""
        if obj == "drawer_cabinet":
            kps = self.drawer_model.keypoints
        else:
            pkg = self.packages[obj]
            kps = {k: (v["link"], np.asarray(v["position"], float),
                       np.asarray(v.get("orientation") or DOWN_QUAT, float)) for k, v in pkg["keypoints"].items()}
        for alias in KEYPOINT_ALIASES.get(obj, {}).get(name, (name,)):
            if alias in kps:
                return kps[alias]
        return None

    def keypoint_names(self, obj: str) -> list[str]:
        if obj not in self.objects:
            raise KeyError(f"unknown object {obj!r}; valid objects: {list(self.objects)}")
        names = set(self.packages[obj]["keypoints"]) | set(KEYPOINT_ALIASES.get(obj, {}))
        if obj == "drawer_cabinet":
            names |= set(self.drawer_model.keypoints)
        return sorted(n for n in names if self._package_keypoint(obj, n) is not None) + list(DERIVED_KEYPOINTS[obj])

    def keypoint_pose(self, obj: str, name: str) -> tuple[torch.Tensor, torch.Tensor]:
        """World pose (pos [N, 3], quat [N, 4]) of keypoint ``name`` of ``obj``: a package keypoint
        (its link's pose composed with the package offset) or a derived target:
        ``handle_open`` (the handle when the drawer is open by ``drawer_target``), ``front_closed``
        (the drawer's front face where it is when closed, ``PUSH_HEIGHT`` above the handle, the
        TCP pointing down to push with the closed fingers), ``above_inside`` (10 cm above the
        drawer's ``inside`` keypoint moved to the middle of the tray's part out of the carcass at
        the target opening, turned a quarter about the vertical so that a banana held across the
        fingers lies along the drawer's width)."""
        p, q = self._memoised(("keypoint", obj, name), lambda: self._keypoint_pose(obj, name))
        return p.clone(), q.clone()

    def _keypoint_pose(self, obj: str, name: str) -> tuple[torch.Tensor, torch.Tensor]:
        valid = self.keypoint_names(obj)
        if name not in valid:
            raise KeyError(f"unknown keypoint {name!r} of {obj!r}; valid keypoints: {valid}")
        if name in DERIVED_KEYPOINTS[obj]:
            base = {"handle_open": "handle", "front_closed": "handle", "above_inside": "inside"}[name]
            p, q = self.keypoint_pose(obj, base)
            up = torch.tensor([0.0, 0.0, 1.0], device=p.device)
            axis_w = self._drawer_axis_world()
            if name == "above_inside":
                # over the middle of the part of the tray out of the carcass at the target opening,
                # turned a quarter about the TCP's z: an object held across the fingers then lies
                # along the drawer's width (the open part of the tray is short)
                dm = self.drawer_model
                shift = dm.body_front - self.drawer_target / 2 - float(dm.keypoints["inside"][1] @ dm.axis)
                quarter = torch.tensor([[np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)]], device=q.device, dtype=q.dtype)
                return p + axis_w * shift + 0.10 * up, _quat_mul(q, quarter.expand_as(q))
            if name == "handle_open":
                return p + axis_w * (self.drawer_target - self.drawer_opening)[:, None], q
            _, q_down = self.keypoint_pose(obj, "inside")
            face = p - axis_w * (self.drawer_opening[:, None] + self.drawer_model.handle_depth)
            return face + self.PUSH_HEIGHT * up, q_down
        link_name, pos, quat = self._package_keypoint(obj, name)
        entity = self.objects[obj]
        link = entity.links_map[link_name] if hasattr(entity, "links_map") else entity
        kp = Pose.create_from_pq(p=torch.as_tensor(pos, dtype=torch.float32, device=self.device)[None],
                                 q=torch.as_tensor(quat, dtype=torch.float32, device=self.device)[None])
        pose = link.pose * kp
        return pose.p, pose.q

    # ------------------------------------------------------------------ state
    @property
    def drawer_opening(self) -> torch.Tensor:
        return self.cabinet.get_qpos()[:, self._drawer_qidx]

    def set_drawer_opening(self, opening, carry_banana: bool = False) -> None:
        """Teleport the drawer to ``opening`` metres (scalar or [N]), at rest; with
        ``carry_banana`` the banana moves with it (scripted states and tests)."""
        q = torch.as_tensor(opening, dtype=torch.float32, device=self.device).reshape(-1).expand(self.num_envs)
        before = self.drawer_link.pose.p.clone()
        qpos = self.cabinet.get_qpos().clone()
        qpos[:, self._drawer_qidx] = q
        self.cabinet.set_qpos(qpos)
        self.cabinet.set_qvel(torch.zeros_like(qpos))
        if carry_banana:
            shift = self.drawer_link.pose.p - before
            pose = self.banana.pose
            self.banana.set_pose(Pose.create_from_pq(p=pose.p + shift, q=pose.q))
            self.banana.set_linear_velocity(torch.zeros(self.num_envs, 3, device=self.device))
            self.banana.set_angular_velocity(torch.zeros(self.num_envs, 3, device=self.device))

    def _drawer_axis_world(self) -> torch.Tensor:
        rot = self.drawer_link.pose.to_transformation_matrix()[:, :3, :3]
        return rot @ torch.as_tensor(self.drawer_model.axis, dtype=torch.float32, device=self.device)

    def _dist_tcp(self, obj: str, name: str) -> torch.Tensor:
        p, _ = self.keypoint_pose(obj, name)
        return torch.linalg.norm(self.agent.tcp_pose.p - p, dim=-1)

    def _handle_grasped(self) -> torch.Tensor:
        return self._memoised("handle_grasped", lambda: self.agent.is_grasping(self.drawer_link)).clone()

    def _banana_grasped(self) -> torch.Tensor:
        return self._memoised("banana_grasped", lambda: self.agent.is_grasping(self.banana)).clone()

    def _step_success_grasp_handle(self) -> torch.Tensor:
        return (self._dist_tcp("drawer_cabinet", "handle") <= 0.015) & self._handle_grasped()

    def _banana_in_tray_frame(self) -> torch.Tensor:
        def f():
            p, _ = self.keypoint_pose("banana", "grasp")  # on the banana's centre line
            return (self.drawer_link.pose.inv() * Pose.create_from_pq(p=p)).p

        return self._memoised("banana_in_tray", f).clone()

    @property
    def banana_in_drawer(self) -> torch.Tensor:
        p = self._banana_in_tray_frame()
        lo = torch.as_tensor(self.drawer_model.tray_lo, dtype=torch.float32, device=self.device)
        hi = torch.as_tensor(self.drawer_model.tray_hi, dtype=torch.float32, device=self.device)
        return ((p >= lo) & (p <= hi)).all(-1)

    def _banana_to_tray_dist(self) -> torch.Tensor:
        p = self._banana_in_tray_frame()
        c = torch.as_tensor(self.drawer_model.keypoints["inside"][1], dtype=torch.float32, device=self.device)
        return torch.linalg.norm(p - c, dim=-1)

    # ------------------------------------------------------------------ episodes
    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        with torch.device(self.device):
            b = len(env_idx)
            reset_robot_to_rest(self.agent, b, self.robot_init_qpos_noise)

            rng = self._batched_episode_rng[env_idx]
            jx, jy, jyaw = self.placement_jitter
            # the cabinet placed by its handle (drawer closed): handle_x in front of the base
            h = self.drawer_model.handle_in_root
            cab = np.stack([self.handle_x - h[0] + rng.uniform(-jx, jx), -h[1] + rng.uniform(-jy, jy), np.zeros(b)], -1)
            cab_yaw = rng.uniform(-jyaw, jyaw)
            ban = np.stack([0.5 + rng.uniform(-2 * jx, 2 * jx), -0.33 + rng.uniform(-jy, jy), np.full(b, 0.002)], -1)
            ban_yaw = rng.uniform(-3 * jyaw, 3 * jyaw)
            self.cabinet.set_pose(Pose.create_from_pq(p=torch.as_tensor(cab, dtype=torch.float32),
                                                      q=torch.as_tensor(_yaw_quat(cab_yaw), dtype=torch.float32)))
            self.cabinet.set_qpos(torch.zeros(b, self.cabinet.max_dof))
            self.cabinet.set_qvel(torch.zeros(b, self.cabinet.max_dof))
            self.banana.set_pose(Pose.create_from_pq(p=torch.as_tensor(ban, dtype=torch.float32),
                                                     q=torch.as_tensor(_yaw_quat(ban_yaw), dtype=torch.float32)))
            self.banana.set_linear_velocity(torch.zeros(b, 3))
            self.banana.set_angular_velocity(torch.zeros(b, 3))
            self.placements = {"cabinet_pos": cab, "cabinet_yaw": cab_yaw, "banana_pos": ban, "banana_yaw": ban_yaw}
            if self.world == "proxy-real" and not self.gpu_sim_enabled:
                self._randomize_physics(env_idx, rng)
            self.step_index[env_idx] = 0
            if self._pending_action is not None:
                self._pending_valid[env_idx] = False
            self._noise_gen = torch.Generator(device=self.device).manual_seed(int(self._episode_seed[0]))

    def _randomize_physics(self, env_idx, rng):
        """Proxy-real physics of the episode (CPU simulator: per sub-scene)."""
        ranges = self.world_params["physics_ranges"]
        draw = {k: rng.uniform(*ranges[k]) for k in ranges}
        jn = self.drawer_model.joint_name
        jspec = next(j for j in self.packages["drawer_cabinet"]["joints"] if j["name"] == jn)
        if self._nominal is None:
            self._nominal = {"banana_mass": [o.mass for o in self.banana._bodies],
                             "friction": {n: self.packages[n].get("friction", {"static": 0.8, "dynamic": 0.6})
                                          for n in OBJECTS}}
        joint = self.cabinet.joints_map[jn]
        for i, e in enumerate(common.to_numpy(env_idx).tolist()):
            fs = float(draw["friction_scale"][i])
            for name, entity in self.objects.items():
                fr = self._nominal["friction"][name]
                mat = sapien.pysapien.physx.PhysxMaterial(fr["static"] * fs, fr["dynamic"] * fs, 0.0)
                bodies = [lk._objs[e] for lk in entity.links] if hasattr(entity, "links") else [entity._bodies[e]]
                for body in bodies:
                    for shape in body.collision_shapes:
                        shape.set_physical_material(mat)
            self.banana._bodies[e].set_mass(self._nominal["banana_mass"][e] * float(draw["banana_mass_scale"][i]))
            joint._objs[e].set_drive_properties(0.0, float(jspec.get("damping", 0.0)) * float(draw["drawer_damping_scale"][i]))
            joint._objs[e].set_friction(float(jspec.get("friction", 0.0)) * float(draw["drawer_friction_scale"][i]))
        self.world_params["physics"] = {k: v.tolist() for k, v in draw.items()} | {"env_idx": common.to_numpy(env_idx).tolist()}

    # ------------------------------------------------------------------ stepping
    def step(self, action):
        try:
            return super().step(action)
        finally:
            self._memo = None

    def _step_action(self, action):
        """The action, then a memo of keypoint poses and grasp checks until ``step`` returns:
        ``evaluate``, the observation and the dense reward read the same state, and asked fresh
        each step they were most of the executor's time (measured: 11 ms of a 13 ms control
        step, grasp_handle). Outside ``step`` nothing is memoised, so a state set by
        hand (``set_state_dict``, ``set_qpos``) is always read anew."""
        self._memo = None
        out = self._step_action_delayed(action)
        self._memo = {}
        return out

    def _memoised(self, key, fn):
        memo = self._memo
        if memo is None:
            return fn()
        if key not in memo:
            memo[key] = fn()
        return memo[key]

    def _step_action_delayed(self, action):
        """Proxy-real: the action of control step t is applied at step t + 1; on the first step
        after a reset an env holds the joint targets of its reset state."""
        if self.control_delay == 0 or action is None or isinstance(action, dict):
            return super()._step_action(action)
        a = common.to_tensor(action, device=self.device).float()
        if a.ndim == 1:
            a = a[None].expand(self.num_envs, -1)
        a = a.clone()
        if self._pending_action is None or self._pending_action.shape != a.shape:
            self._pending_action = torch.zeros_like(a)
            self._pending_valid = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
        apply, hold = self._pending_action, ~self._pending_valid
        self._pending_action, self._pending_valid = a, torch.ones_like(self._pending_valid)
        self.agent.set_action(apply)
        if hold.any():
            for c in self.agent.controller.controllers.values():
                if getattr(c, "_target_qpos", None) is not None:
                    c._target_qpos[hold] = c._start_qpos[hold]
                    c.set_drive_targets(c._target_qpos)
        super()._step_action(None)
        return apply

    # ------------------------------------------------------------------ task
    def evaluate(self) -> dict[str, torch.Tensor]:
        opening = self.drawer_opening
        in_drawer = self.banana_in_drawer
        succ = {s.name: s.success(self).bool() for s in self.task_steps}
        n = len(self.task_steps)
        idx = self.step_index.clamp(max=n - 1)
        current = torch.stack([succ[s.name] for s in self.task_steps], 0).gather(0, idx[None])[0]
        self.step_index = torch.where(current & (self.step_index < n), self.step_index + 1, self.step_index)
        success = in_drawer & (opening < 0.01) & ~self._banana_grasped()
        info = {"success": success, "drawer_opening": opening, "banana_in_drawer": in_drawer,
                "step_index": self.step_index.clone()}
        info.update({f"step_success/{k}": v for k, v in succ.items()})
        return info

    def _noisy(self, x: torch.Tensor, quat_from: int | None = None) -> torch.Tensor:
        if self.obs_noise_std <= 0:
            return x
        noise = torch.randn(x.shape, generator=self._noise_gen, device=x.device) * self.obs_noise_std
        x = x + noise
        if quat_from is not None:
            q = x[..., quat_from:]
            x = torch.cat([x[..., :quat_from], q / torch.linalg.norm(q, dim=-1, keepdim=True)], -1)
        return x

    def _get_obs_extra(self, info: dict):
        hp, hq = self.keypoint_pose("drawer_cabinet", "handle")
        return dict(
            tcp_pose=self._noisy(self.agent.tcp_pose.raw_pose, 3),
            drawer_opening=self._noisy(self.drawer_opening[:, None]),
            banana_pose=self._noisy(self.banana.pose.raw_pose, 3),
            handle_pose=self._noisy(torch.cat([hp, hq], -1), 3),
            step_index=self.step_index[:, None].float(),
        )

    def compute_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        n = len(self.task_steps)
        rewards = torch.stack([s.reward(self).float() for s in self.task_steps] + [torch.zeros(self.num_envs, device=self.device)], 0)
        idx = info["step_index"].clamp(max=n)
        return self.STEP_BONUS * idx.float() + rewards.gather(0, idx[None])[0]

    def compute_normalized_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        return self.compute_dense_reward(obs, action, info) / (self.STEP_BONUS * len(self.task_steps))

    # ------------------------------------------------------------------ cameras
    def task_camera_images(self) -> dict[str, torch.Tensor]:
        """The task camera now: ``rgb`` [N, H, W, 3] uint8, ``depth`` [N, H, W] float metres
        (camera z, 0 = no reading), ``intrinsic`` [N, 3, 3], ``cam2world_gl`` [N, 4, 4]."""
        self.scene.update_render()
        cam = self.scene.sensors["task_camera"]
        cam.capture()
        obs = cam.get_obs(rgb=True, depth=True, segmentation=False, position=False)
        params = cam.get_params()
        depth = obs["depth"][..., 0].float() / 1000.0  # ManiSkill gives int16 millimetres
        return {"rgb": obs["rgb"], "depth": depth, "intrinsic": params["intrinsic_cv"],
                "cam2world_gl": params["cam2world_gl"]}

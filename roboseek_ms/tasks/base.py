"""The base of every RoboSeek long-horizon task: ``RoboSeekTaskEnv(BaseEnv)``.

What every task needs lives here, so that a task module holds only its scene, placements, step
table, derived keypoints and success (ManiSkill's own tasks are 150-250 lines for the same reason):

- the worlds (:mod:`roboseek_ms.tasks.world`): package resolution (the sim world needs
  reconstructed packages, the library and proxy-real worlds load the ground-truth library);
- proxy-real's per-episode draws: the objects' physics (:class:`ObjectGap`) and the robot's
  (:class:`RobotGap`: joint friction, damping and armature, PD gain scale, actuation latency; the
  sensor side of the gap, encoder, camera and depth errors, is applied by the robot's sensors,
  :class:`roboseek_ms.execute.robot.RobotView`, from the same draw in ``world_params``);
- the sim world's domain randomisation (``domain_randomization=True`` or a ``RobotGap`` / dict of
  ranges): the same kinds of draws in the reconstructed scene, over ranges the *method* picks, so
  that CEM's validation scenes ask whether a refinement survives a robot that is not the model;
- a per-step memo of keypoint poses and grasp checks;
- the step machine: ``step_index`` advances when the current step's predicate holds (the judge's
  bookkeeping; no method reads it), ``step_success/<name>``, the dense reward
  ``STEP_BONUS * step_index + current step's reward``;
- keypoints: package keypoints through ``KEYPOINT_ALIASES``, and the task's derived ones;
- the task camera (``task_camera_images``);
- the task's own state in ``get_state_dict`` / ``set_state_dict`` (ManiSkill's convention), so
  that a snapshot restores the step index, pending actions and controller targets too.

A task subclass sets ``SPEC`` (its objects and robots) and implements ``_load_task_scene``,
``_place(env_idx, rng)``, ``_make_steps()``, ``_evaluate_task()`` and optionally
``derived_keypoint(obj, name)`` and ``_task_obs()``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import sapien
import sapien.physx as physx
import torch
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import common, sapien_utils
from mani_skill.utils.structs.pose import Pose
from mani_skill.utils.structs.types import SimConfig

from roboseek_ms.agents import ROBOT_UIDS
from roboseek_ms.agents.base import CONTROL_FREQ
from roboseek_ms.reconstruct.package import read_package
from roboseek_ms.tasks.objects import DOWN_QUAT
from roboseek_ms.tasks.scene import check_obs_mode, reset_robot_to_rest
from roboseek_ms.tasks.steps import StepsMixin, TaskStep
from roboseek_ms.tasks.world import ObjectGap, RobotGap, check_world, library_packages

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TaskSpec:
    """What a task is made of: its id, the library objects it loads, which of them are articulated
    and how the pipeline captures them (``capture``: object -> {joint: opened value}, the second
    state of a two-state articulation capture, and its articulation template), and its robots."""

    env_id: str
    objects: tuple[str, ...]
    robots: tuple[str, ...]
    capture: dict = field(default_factory=dict)
    """{object: {"qpos": {joint: value}, "template": name}} for articulated objects."""
    fills: tuple[str, ...] = ()
    """Granular fills (:mod:`roboseek_ms.tasks.granular`) the task builds from its own spec in
    every world: the pipeline captures and reconstructs the containers, never the fill."""


class RoboSeekTaskEnv(StepsMixin, BaseEnv):
    """The generic part of a RoboSeek task (module docstring)."""

    SPEC: TaskSpec
    SUPPORTED_REWARD_MODES = ["dense", "normalized_dense", "sparse", "none"]
    STEP_BONUS = 2.0  # dense reward per completed step
    KEYPOINT_ALIASES: dict[str, dict[str, tuple[str, ...]]] = {}
    DERIVED_KEYPOINTS: dict[str, tuple[str, ...]] = {}
    REWARD_STATE: tuple = ()
    """The quantities a step's reward may read (:class:`roboseek_ms.rewardgen.runtime.Quantity`):
    the hand-written rewards' view of the sim world, and generated rewards'."""
    TASK_CAMERA = ([0.05, -0.45, 0.8], [0.5, -0.12, 0.05])  # eye, target
    RENDER_CAMERA = ([0.15, -1.05, 0.8], [0.5, -0.05, 0.1])

    def __init__(self, *args, robot_uids: str | None = None, world: str = "sim", packages: dict | None = None,
                 robot_init_qpos_noise: float = 0.02, task_camera_size: tuple[int, int] = (320, 240),
                 robot_gap: Any = None, object_gap: ObjectGap | None = None, control_delay: int | None = None,
                 domain_randomization: Any = None, **kwargs):
        spec = self.SPEC
        check_obs_mode(spec.env_id, kwargs.get("obs_mode"))
        robot_uids = robot_uids or spec.robots[0]
        if robot_uids not in spec.robots:
            valid = [r for r in ROBOT_UIDS if r in spec.robots]
            raise ValueError(f"{spec.env_id} runs on {valid}: robot_uids must be one of them, got {robot_uids!r}")
        self.world = check_world(world, spec.env_id)
        proxy = world == "proxy-real"
        self.package_dirs = self._resolve_packages(world, packages)
        self.packages = {k: read_package(p) for k, p in self.package_dirs.items()}
        self.robot_init_qpos_noise = float(robot_init_qpos_noise)
        self.task_camera_size = tuple(map(int, task_camera_size))
        # the sim world's domain randomisation (the method's choice): the same kinds of draws as
        # proxy-real's gap, over ranges the method picks (True: RobotGap's and ObjectGap's defaults)
        dr = world == "sim" and domain_randomization not in (None, False)
        if domain_randomization not in (None, False) and world != "sim":
            raise ValueError(f"{spec.env_id}: domain_randomization is the sim world's (the method's); "
                             f"world {world!r} has its own physics (robot_gap, object_gap)")
        if proxy:
            gap = RobotGap.coerce(robot_gap)
        elif dr:
            gap = RobotGap.coerce(None if domain_randomization is True else domain_randomization)
        else:
            gap = RobotGap.none()
        if control_delay is not None:  # the spelling of the first stage: a fixed latency
            if int(control_delay) < 0:
                raise ValueError(f"control_delay must be >= 0 control steps, got {control_delay}")
            gap = RobotGap(**{**gap.as_dict(), "latency_steps": (int(control_delay), int(control_delay))})
        self.robot_gap = gap
        self.object_gap = (object_gap or ObjectGap()) if (proxy or dr) else None
        self.world_params: dict[str, Any] = {
            "world": world, "domain_randomization": dr, "packages": {k: str(v) for k, v in self.package_dirs.items()},
            "robot_gap": gap.as_dict(), "object_gap": self.object_gap.as_dict() if self.object_gap else {},
            "physics": {}, "robot": {},
        }
        self._latency = torch.zeros(1, dtype=torch.long)
        self._queue: list[torch.Tensor] = []
        self._memo: dict | None = None
        self._nominal: dict | None = None
        self.task_steps = self._make_steps()
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    # ------------------------------------------------------------------ worlds
    def _resolve_packages(self, world: str, packages: dict | None) -> dict[str, Path]:
        objects = self.SPEC.objects
        env_id = self.SPEC.env_id
        if packages:
            unknown = set(packages) - set(objects)
            if unknown:
                raise KeyError(f"{env_id}: unknown package key(s) {sorted(unknown)}; valid: {list(objects)}")
        if world in ("proxy-real", "library"):
            if packages:
                log.warning("%s: world=%r uses the ground-truth library; the given packages are ignored", env_id, world)
            return library_packages(objects)
        missing = [c for c in objects if c not in (packages or {})]
        if missing:
            raise ValueError(f"{env_id}: the sim world is built from reconstructed packages, and none is given for "
                             f"{missing}: pass packages={{{', '.join(repr(c) + ': dir' for c in objects)}}} (written by "
                             f"`roboseek pipeline` or `roboseek reconstruct`), or ask for world='library' for the "
                             f"ground-truth geometry")
        return {c: Path(packages[c]) for c in objects}

    # ------------------------------------------------------------------ configuration
    @property
    def _default_sim_config(self):
        return SimConfig(sim_freq=100, control_freq=CONTROL_FREQ)

    @property
    def _default_sensor_configs(self):
        w, h = self.task_camera_size
        pose = sapien_utils.look_at(eye=self.TASK_CAMERA[0], target=self.TASK_CAMERA[1])
        return [CameraConfig("task_camera", pose=pose, width=w, height=h, fov=1.0, near=0.01, far=5)]

    @property
    def _default_human_render_camera_configs(self):
        pose = sapien_utils.look_at(eye=self.RENDER_CAMERA[0], target=self.RENDER_CAMERA[1])
        return CameraConfig("render_camera", pose=pose, width=512, height=512, fov=1.0, near=0.01, far=20)

    def _load_agent(self, options: dict):
        super()._load_agent(options, sapien.Pose(p=[0, 0, 0]))

    def _load_scene(self, options: dict):
        self.objects: dict[str, Any] = {}
        self._load_task_scene(options)
        self._nominal = None
        self.step_index = torch.zeros(self.num_envs, dtype=torch.long, device=self.device)

    # ------------------------------------------------------------------ hooks
    def _load_task_scene(self, options: dict) -> None:
        raise NotImplementedError

    def _place(self, env_idx: torch.Tensor, rng) -> None:
        raise NotImplementedError

    def _make_steps(self) -> tuple[TaskStep, ...]:
        raise NotImplementedError

    def _evaluate_task(self) -> dict[str, torch.Tensor]:
        """{"success": [N] bool, ...}: the task's predicates and measurements."""
        raise NotImplementedError

    def derived_keypoint(self, obj: str, name: str) -> tuple[torch.Tensor, torch.Tensor] | None:
        """A target derived from package keypoints (ground truth, as every env keypoint)."""
        return None

    def _task_obs(self) -> dict[str, torch.Tensor]:
        return {}

    # ------------------------------------------------------------------ episodes
    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        with torch.device(self.device):

            b = len(env_idx)
            reset_robot_to_rest(self.agent, b, self.robot_init_qpos_noise)
            rng = self._batched_episode_rng[env_idx]
            self._place(env_idx, rng)
            if self.object_gap is not None and not self.gpu_sim_enabled:  # proxy-real, or the sim world's DR
                self._draw_physics(env_idx, rng)
            self.step_index[env_idx] = 0
            self._queue = []

    def _draw_physics(self, env_idx, rng) -> None:
        """Proxy-real's objects and robot for the episode, or the sim world's domain randomisation
        (CPU simulator: per sub-scene)."""
        og, rg = self.object_gap, self.robot_gap
        agent = self.agent
        if self._nominal is None:
            self._nominal = {
                "mass": {n: [o.mass for o in e._bodies] for n, e in self.objects.items() if not hasattr(e, "links")},
                "friction": {n: self.packages[n].get("friction", {"static": 0.8, "dynamic": 0.6}) for n in self.objects},
            }
        b = len(env_idx)
        draw = {"friction_scale": rng.uniform(*og.friction_scale), "mass_scale": rng.uniform(*og.mass_scale),
                "joint_damping_scale": rng.uniform(*og.joint_damping_scale),
                "joint_friction_scale": rng.uniform(*og.joint_friction_scale),
                "pd_gain_scale": rng.uniform(*rg.pd_gain_scale),
                "latency_steps": np.asarray(rng.randint(rg.latency_steps[0], rg.latency_steps[1] + 1)).reshape(b)}
        dof = len(agent.arm_joint_names)
        robot = {k: np.asarray(rng.uniform(*getattr(rg, k), size=dof)).reshape(b, dof)
                 for k in ("joint_friction", "joint_damping", "armature")}
        k0 = np.broadcast_to(agent.arm_stiffness, (dof,))
        d0 = np.broadcast_to(agent.arm_damping, (dof,))
        f0 = np.broadcast_to(agent.arm_force_limit, (dof,))
        for i, e in enumerate(common.to_numpy(env_idx).tolist()):
            fs = float(np.asarray(draw["friction_scale"]).reshape(b)[i])
            for name, entity in self.objects.items():
                fr = self._nominal["friction"][name]
                mat = physx.PhysxMaterial(fr["static"] * fs, fr["dynamic"] * fs, 0.0)
                bodies = [lk._objs[e] for lk in entity.links] if hasattr(entity, "links") else [entity._bodies[e]]
                for body in bodies:
                    for shape in body.collision_shapes:
                        shape.set_physical_material(mat)
                if name in self._nominal["mass"]:
                    entity._bodies[e].set_mass(self._nominal["mass"][name][e] * float(np.asarray(draw["mass_scale"]).reshape(b)[i]))
                elif hasattr(entity, "links"):
                    for jspec in self.packages[name].get("joints", []):
                        if jspec["type"] in ("prismatic", "revolute", "continuous") and jspec["name"] in entity.joints_map:
                            joint = entity.joints_map[jspec["name"]]._objs[e]
                            joint.set_drive_properties(0.0, float(jspec.get("damping", 0.0))
                                                       * float(np.asarray(draw["joint_damping_scale"]).reshape(b)[i]))
                            joint.set_friction(float(jspec.get("friction", 0.0))
                                               * float(np.asarray(draw["joint_friction_scale"]).reshape(b)[i]))
            gs = float(np.asarray(draw["pd_gain_scale"]).reshape(b)[i])
            for j, jn in enumerate(agent.arm_joint_names):
                o = agent.robot.active_joints_map[jn]._objs[e]
                # friction and armature after the build (a friction given at build time is dropped)
                o.set_drive_properties(float(k0[j]) * gs, (float(d0[j]) + float(robot["joint_damping"][i, j])) * gs,
                                       float(f0[j]), "force")
                o.set_friction(float(robot["joint_friction"][i, j]))
                o.set_armature([float(robot["armature"][i, j])])
        self._latency = torch.as_tensor(draw["latency_steps"], dtype=torch.long).reshape(b)
        self.world_params["physics"] = {k: np.asarray(v).reshape(b).tolist() for k, v in draw.items()} | {
            "env_idx": common.to_numpy(env_idx).tolist()}
        self.world_params["robot"] = {k: v.tolist() for k, v in robot.items()}

    # ------------------------------------------------------------------ stepping
    def step(self, action):
        try:
            return super().step(action)
        finally:
            self._memo = None

    def _step_action(self, action):
        """The action (through proxy-real's latency), then a memo of keypoint poses and grasp
        checks until ``step`` returns: ``evaluate``, the observation and the dense reward read the
        same state, and asked fresh each step they were most of the executor's time (measured:
        11 ms of a 13 ms control step, grasp_handle). Outside ``step`` nothing is memoised, so a
        state set by hand (``set_state_dict``, ``set_qpos``) is always read anew. A non-finite
        action is refused (a NaN joint target would poison the simulator's state for the episode)."""
        self._memo = None
        if action is not None and not isinstance(action, dict) and not torch.isfinite(
                common.to_tensor(action, device=self.device)).all():
            raise ValueError(f"{self.SPEC.env_id}: the action has non-finite entries (NaN or inf): {action}")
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
        """Proxy-real (and the sim world's DR): the action of control step t is applied at step t + L (L the episode's
        latency draw, per env); until an env's first action arrives it holds the joint targets of
        its reset state."""
        lat = self._latency  # zero unless the episode drew a latency (proxy-real, the sim world's DR)
        if int(lat.max()) == 0 or action is None or isinstance(action, dict):
            return super()._step_action(action)
        a = common.to_tensor(action, device=self.device).float()
        if a.ndim == 1:
            a = a[None].expand(self.num_envs, -1)
        lat = lat.to(self.device).expand(self.num_envs) if lat.numel() == 1 else lat.to(self.device)
        self._queue.append(a.clone())
        depth = len(self._queue)
        # env e applies the action sent lat[e] steps ago, or holds where none has arrived yet
        idx = depth - 1 - lat
        hold = idx < 0
        apply = torch.stack([self._queue[max(int(i), 0)][e] for e, i in enumerate(idx.tolist())])
        keep = int(lat.max())
        if depth > keep:
            self._queue = self._queue[depth - keep - 1:]
        self.agent.set_action(apply)
        if hold.any():
            for c in self.agent.controller.controllers.values():
                if getattr(c, "_target_qpos", None) is not None:
                    c._target_qpos[hold] = c._start_qpos[hold]
                    c.set_drive_targets(c._target_qpos)
        super()._step_action(None)
        return apply

    # ------------------------------------------------------------------ state
    def get_state_dict(self):
        """ManiSkill's state dict plus the task's own: the step index, the controllers' joint
        targets, the actions in flight (proxy-real's latency) and the elapsed steps."""
        state = super().get_state_dict()
        # every leaf [N, D], ManiSkill's shape for state (its trajectory tools index [-1, :])
        task = {"step_index": self.step_index[:, None].float(), "elapsed_steps": self._elapsed_steps[:, None].float()}
        targets = {}
        for n, c in self.agent.controller.controllers.items():
            if getattr(c, "_target_qpos", None) is not None:
                targets[n] = {"start_qpos": c._start_qpos.clone(), "target_qpos": c._target_qpos.clone()}
        task["controller"] = targets
        # the actions in flight, in a fixed shape [N, L + 1, A] with their count (trajectory files
        # need the same keys and shapes at every step)
        width = int(self.robot_gap.latency_steps[1]) + 1
        adim = int(np.prod(self.agent.single_action_space.shape))
        queue = torch.zeros(self.num_envs, width, adim, device=self.device)
        for i, a in enumerate(self._queue[-width:]):
            queue[:, i] = a
        task["action_queue"] = queue.reshape(self.num_envs, -1)
        task["action_queue_len"] = torch.full((self.num_envs, 1), float(min(len(self._queue), width)), device=self.device)
        state["task"] = task
        return state

    def set_state_dict(self, state: dict, env_idx: torch.Tensor = None):
        state = dict(state)
        task = state.pop("task", None)
        super().set_state_dict(state, env_idx)
        if task is None:
            return
        unbatched = np.ndim(task["step_index"]) == 1  # one env's state [D] (trajectory files)

        def tensor(v):
            if isinstance(v, dict):
                return {k: tensor(x) for k, x in v.items()}
            t = common.to_tensor(v, device=self.device)
            return t[None] if unbatched else t

        task = tensor(task)
        self.step_index = task["step_index"][:, 0].round().long()
        self._elapsed_steps = task["elapsed_steps"][:, 0].round().to(self._elapsed_steps.dtype)
        for n, c in self.agent.controller.controllers.items():
            saved = task.get("controller", {}).get(n)
            if saved is not None:
                c._start_qpos, c._target_qpos = saved["start_qpos"].clone().float(), saved["target_qpos"].clone().float()
                c.set_drive_targets(c._target_qpos)
        n = int(round(float(task["action_queue_len"].reshape(-1)[0])))
        adim = int(np.prod(self.agent.single_action_space.shape))
        queue = task["action_queue"].float().reshape(self.num_envs, -1, adim)
        self._queue = [queue[:, i].clone() for i in range(n)]
        self._memo = None

    # ------------------------------------------------------------------ keypoints
    def _package_keypoint(self, obj: str, name: str):
        """(link name, position, quat) of a package keypoint, through the aliases."""

        pkg = self.packages[obj]
        kps = {k: (v["link"], np.asarray(v["position"], float), np.asarray(v.get("orientation") or DOWN_QUAT, float))
               for k, v in pkg["keypoints"].items()}
        kps.update(self._model_keypoints(obj))
        for alias in self.KEYPOINT_ALIASES.get(obj, {}).get(name, (name,)):
            if alias in kps:
                return kps[alias]
        return None

    def _model_keypoints(self, obj: str) -> dict:
        """Keypoints an object model adds or overrides (link, position, quat); by default those
        :meth:`package_keypoints` derives from the package's geometry."""
        return self.package_keypoints(obj, self.packages[obj])

    @classmethod
    def package_keypoints(cls, obj: str, pkg: dict) -> dict:
        """Keypoints a package lacks (a reconstruction has ``top`` and ``center`` only), derived from
        its geometry alone by the task's rule: {name: (link, position [3] in the link's frame, quat
        wxyz)}. No state of an episode enters, so a method that registers its own reconstruction
        reads them off it too (``eval/methods.py``); the sim world's ground truth is the same rule's."""
        return {}

    def keypoint_names(self, obj: str) -> list[str]:
        if obj not in self.objects:
            raise KeyError(f"unknown object {obj!r}; valid objects: {list(self.objects)}")
        names = set(self.packages[obj]["keypoints"]) | set(self.KEYPOINT_ALIASES.get(obj, {})) | set(self._model_keypoints(obj))
        return (sorted(n for n in names if self._package_keypoint(obj, n) is not None)
                + list(self.DERIVED_KEYPOINTS.get(obj, ())))

    def keypoint_pose(self, obj: str, name: str) -> tuple[torch.Tensor, torch.Tensor]:
        """Ground-truth world pose (pos [N, 3], quat [N, 4]) of keypoint ``name`` of ``obj``: a
        package keypoint (its link's pose composed with the package offset) or a derived target."""
        p, q = self._memoised(("keypoint", obj, name), lambda: self._keypoint_pose(obj, name))
        return p.clone(), q.clone()

    def _keypoint_pose(self, obj: str, name: str) -> tuple[torch.Tensor, torch.Tensor]:
        valid = self.keypoint_names(obj)
        if name not in valid:
            raise KeyError(f"unknown keypoint {name!r} of {obj!r}; valid keypoints: {valid}")
        if name in self.DERIVED_KEYPOINTS.get(obj, ()):
            return self.derived_keypoint(obj, name)
        link_name, pos, quat = self._package_keypoint(obj, name)
        entity = self.objects[obj]
        link = entity.links_map[link_name] if hasattr(entity, "links_map") else entity
        kp = Pose.create_from_pq(p=torch.as_tensor(pos, dtype=torch.float32, device=self.device)[None],
                                 q=torch.as_tensor(quat, dtype=torch.float32, device=self.device)[None])
        pose = link.pose * kp
        return pose.p, pose.q

    def grasped(self, entity) -> torch.Tensor:
        """[N] bool: the gripper holds ``entity`` (an actor or a link), memoised per control step."""
        return self._memoised(("grasped", entity.name), lambda: self.agent.is_grasping(entity)).clone()

    # ------------------------------------------------------------------ task
    def evaluate(self) -> dict[str, torch.Tensor]:
        info = self._evaluate_task()
        succ = {s.name: s.success(self).bool() for s in self.task_steps}
        n = len(self.task_steps)
        idx = self.step_index.clamp(max=n - 1)
        current = torch.stack([succ[s.name] for s in self.task_steps], 0).gather(0, idx[None])[0]
        self.step_index = torch.where(current & (self.step_index < n), self.step_index + 1, self.step_index)
        info["step_index"] = self.step_index.clone()
        info.update({f"step_success/{k}": v for k, v in succ.items()})
        return info

    def _get_obs_extra(self, info: dict):
        return dict(tcp_pose=self.agent.tcp_pose.raw_pose, step_index=self.step_index[:, None].float(), **self._task_obs())

    def compute_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        n = len(self.task_steps)
        rewards = torch.stack([s.reward(self).float() for s in self.task_steps]
                              + [torch.zeros(self.num_envs, device=self.device)], 0)
        idx = info["step_index"].clamp(max=n)
        return self.STEP_BONUS * idx.float() + rewards.gather(0, idx[None])[0]

    def compute_normalized_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        return self.compute_dense_reward(obs, action, info) / (self.STEP_BONUS * len(self.task_steps))

    # ------------------------------------------------------------------ cameras
    def task_camera_images(self) -> dict[str, torch.Tensor]:
        """The task camera now, as the simulator renders it (no sensor noise; the robot's sensors
        add the world's noise): ``rgb`` [N, H, W, 3] uint8, ``depth`` [N, H, W] float metres
        (camera z, 0 = no reading), ``intrinsic`` [N, 3, 3], ``cam2world_gl`` [N, 4, 4]."""
        self.scene.update_render()
        cam = self.scene.sensors["task_camera"]
        cam.capture()
        obs = cam.get_obs(rgb=True, depth=True, segmentation=False, position=False)
        params = cam.get_params()
        depth = obs["depth"][..., 0].float() / 1000.0  # ManiSkill gives int16 millimetres
        return {"rgb": obs["rgb"], "depth": depth, "intrinsic": params["intrinsic_cv"],
                "cam2world_gl": params["cam2world_gl"]}

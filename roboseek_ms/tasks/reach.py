"""RoboSeek-Reach-v1: the embodied actuator's training ground."""

from __future__ import annotations

import math
from dataclasses import dataclass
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
from roboseek_ms.keypoints.attention import AttentionSpace
from roboseek_ms.tasks.rewards import ReachRewardWeights, reach_reward, reach_reward_terms
from roboseek_ms.tasks.scene import build_keypoint_marker, build_tabletop, check_obs_mode, reset_robot_to_rest
from roboseek_ms.utils.io import config_from_dict

# Reachable tabletop regions in front of each robot, TCP pointing down (checked by IK in
# tests/test_reach.py::test_default_attention_space_is_reachable).
DEFAULT_ATTENTION_SPACES = {
    # x up to 0.56 m: out to 0.60 m (the space until December 2026, which the packaged actuator
    # was trained on) 1.1 % of keypoints were out of reach to 1 cm / 0.1 rad, the tilted ones far
    # out, with the wrist (joint_6) at its 2.09 rad limit; to 0.56 m, 0.2 %.
    "kinova_gen3": AttentionSpace(
        center_pos=(0.45, 0.0, 0.18), center_quat=(0.0, 1.0, 0.0, 0.0),
        half_extents=(0.11, 0.25, 0.1), cone_half_angle=0.5, twist_half_range=math.pi / 4,
    ),
    # The Piper's wrist pitch stops at +-1.22 rad: straight down it reaches only low and near, so
    # its approach axis is tilted 0.5 rad forward from vertical (its natural tabletop pose). Twist
    # +-0.6 rad: with +-pi/4 (until December 2026) 0.8 % of keypoints, in the near corners, needed
    # more than the wrist roll's +-2.09 rad; with 0.6, 0.4 %.
    "piper": AttentionSpace(
        center_pos=(0.24, 0.0, 0.1), center_quat=(0.2474, 0.0, 0.9689, 0.0),
        half_extents=(0.06, 0.1, 0.04), cone_half_angle=0.3, twist_half_range=0.6,
    ),
}


# human render camera (eye, target) per robot: the Piper is about half the Gen3's size
RENDER_VIEWS = {
    "kinova_gen3": ([0.95, 0.75, 0.65], [0.25, 0.0, 0.25]),
    "piper": ([0.55, 0.45, 0.38], [0.12, 0.0, 0.12]),
}


@dataclass(frozen=True)
class ReachRandomization:
    """Domain randomisation of the robot's dynamics and initial state. The initial velocities are
    drawn every episode. The dynamics are drawn every episode on the CPU simulator; on the GPU
    simulator once per sub-scene when the scene is built, before the GPU simulation starts (link
    masses cannot change after that; ManiSkill's domain randomisation guide)."""

    init_qvel_std: float = 0.05
    """rad/s, Gaussian, on the arm joints."""
    stiffness_scale: tuple[float, float] = (0.8, 1.2)
    damping_scale: tuple[float, float] = (0.8, 1.2)
    joint_friction: tuple[float, float] = (0.0, 0.05)
    mass_scale: tuple[float, float] = (0.85, 1.15)

    @classmethod
    def coerce(cls, value) -> ReachRandomization | None:
        if value is None or value is False:
            return None
        if value is True:
            return cls()
        if isinstance(value, cls):
            return value
        if isinstance(value, dict):
            return config_from_dict(cls, value, "domain_randomization")
        raise TypeError(f"domain_randomization must be a bool, a dict or ReachRandomization, got {type(value).__name__}")


def _uniform(lo_hi, n) -> torch.Tensor:
    lo, hi = lo_hi
    return lo + (hi - lo) * torch.rand(n)


@register_env("RoboSeek-Reach-v1", max_episode_steps=100)
class ReachEnv(BaseEnv):
    """
    **Task description:** drive the TCP to a keypoint pose (position and orientation) sampled
    from an attention space; the embodied actuator learns here to reach any keypoint.

    **Randomizations:**
    - the keypoint pose, uniform over ``attention_space`` (a box in position, a cone about the
      approach axis plus a twist in orientation; see :class:`AttentionSpace`), in the base frame
    - the robot's initial joint positions: the ``rest`` keyframe plus N(0, robot_init_qpos_noise)

    **Success conditions:** the TCP lies within ``success_pos_tol`` metres (default 1 cm) and
    ``success_rot_tol`` radians (default 0.1) of the keypoint.

    **Observations** (``_get_obs_extra``): ``joint_sin`` and ``joint_cos`` of the arm joints,
    ``prev_action`` (the last action applied), ``keypoint_pose`` and ``tcp_pose`` (p, wxyz).

    **Reward:** the paper's dense reward (:mod:`roboseek_ms.tasks.rewards`); every term is
    reported unweighted in ``info`` under ``reward/<term>``.

    ``domain_randomization=True`` (or a dict of :class:`ReachRandomization` fields) randomises the
    initial joint velocities, PD stiffness and damping, joint friction and link masses.

    Reset options: ``keypoint_pos`` [b, 3] and ``keypoint_quat`` [b, 4] set the keypoints of the
    reset envs instead of sampling them (CEM rolls out chosen keypoints this way).
    """

    SUPPORTED_ROBOTS = list(ROBOT_UIDS)
    SUPPORTED_REWARD_MODES = ["dense", "normalized_dense", "sparse", "none"]

    def __init__(
        self,
        *args,
        robot_uids: str = "kinova_gen3",
        attention_space: AttentionSpace | dict | None = None,
        success_pos_tol: float = 0.01,
        success_rot_tol: float = 0.1,
        reward_weights: ReachRewardWeights | dict | None = None,
        robot_init_qpos_noise: float = 0.02,
        terminate_on_success: bool = True,
        domain_randomization: bool | dict | ReachRandomization = False,
        **kwargs,
    ):
        if robot_uids not in ROBOT_UIDS:
            raise ValueError(f"RoboSeek-Reach-v1: unknown robot_uids {robot_uids!r}; valid: {list(ROBOT_UIDS)}")
        check_obs_mode("RoboSeek-Reach-v1", kwargs.get("obs_mode"))
        self.attention_space = AttentionSpace.coerce(attention_space, DEFAULT_ATTENTION_SPACES[robot_uids])
        if success_pos_tol <= 0 or success_rot_tol <= 0:
            raise ValueError(f"success tolerances must be > 0, got {success_pos_tol}, {success_rot_tol}")
        self.success_pos_tol = float(success_pos_tol)
        self.success_rot_tol = float(success_rot_tol)
        if isinstance(reward_weights, dict):
            reward_weights = ReachRewardWeights(**reward_weights)
        self.reward_weights = reward_weights or ReachRewardWeights()
        self.robot_init_qpos_noise = float(robot_init_qpos_noise)
        self.terminate_on_success = terminate_on_success
        self.randomization = ReachRandomization.coerce(domain_randomization)
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    # ------------------------------------------------------------------ configuration
    @property
    def _default_sim_config(self):
        return SimConfig(sim_freq=100, control_freq=CONTROL_FREQ)

    @property
    def _default_sensor_configs(self):
        pose = sapien_utils.look_at(eye=[1.0, 0.0, 0.7], target=[0.35, 0.0, 0.1])
        return [CameraConfig("base_camera", pose=pose, width=128, height=128, fov=np.pi / 2, near=0.01, far=10)]

    @property
    def _default_human_render_camera_configs(self):
        eye, target = RENDER_VIEWS[self.robot_uids]
        pose = sapien_utils.look_at(eye=eye, target=target)
        return CameraConfig("render_camera", pose=pose, width=512, height=512, fov=1.0, near=0.01, far=20)

    # ------------------------------------------------------------------ scene
    def _load_agent(self, options: dict):
        super()._load_agent(options, sapien.Pose(p=[0, 0, 0]))

    def _load_scene(self, options: dict):
        build_tabletop(self.scene)
        self.keypoint = build_keypoint_marker(self.scene)
        self._init_action_buffers(self.agent.single_action_space.shape[0])
        if self.randomization is not None and self.gpu_sim_enabled:
            self._randomize_dynamics()  # each sub-scene's robot its own, before the GPU sim starts

    def _init_action_buffers(self, act_dim: int):
        self._last_action = torch.zeros(self.num_envs, act_dim, device=self.device)
        self._prev_action = torch.zeros(self.num_envs, act_dim, device=self.device)

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        with torch.device(self.device):
            b = len(env_idx)
            qpos = reset_robot_to_rest(self.agent, b, self.robot_init_qpos_noise)
            if self.randomization is not None:
                qvel = torch.zeros_like(qpos)
                n_arm = len(self.agent.arm_joint_names)
                qvel[:, :n_arm] = torch.randn(b, n_arm) * self.randomization.init_qvel_std
                self.agent.robot.set_qvel(qvel)
                if not self.gpu_sim_enabled:
                    self._randomize_dynamics()
            if "keypoint_pos" in options or "keypoint_quat" in options:
                pos, quat = self._keypoint_options(options, b)
            else:
                pos, quat = self.attention_space.sample(b)
            self.keypoint.set_pose(Pose.create_from_pq(p=pos.to(self.device), q=quat.to(self.device)))
            act_dim = self.agent.single_action_space.shape[0]  # the control mode may have changed
            if self._last_action.shape[1] != act_dim:
                self._init_action_buffers(act_dim)
            self._last_action[env_idx] = 0
            self._prev_action[env_idx] = 0

    def _keypoint_options(self, options: dict, b: int) -> tuple[torch.Tensor, torch.Tensor]:
        """``keypoint_pos`` [b, 3] and ``keypoint_quat`` [b, 4] (wxyz) from reset options, both given."""
        missing = [k for k in ("keypoint_pos", "keypoint_quat") if k not in options]
        if missing:
            raise ValueError(f"RoboSeek-Reach-v1 reset options: {missing[0]!r} missing; give keypoint_pos [{b}, 3] "
                             f"and keypoint_quat [{b}, 4] (wxyz) together")
        out = []
        for key, n in (("keypoint_pos", 3), ("keypoint_quat", 4)):
            value = common.to_tensor(options[key], device=self.device).float()
            if value.numel() != b * n:
                raise ValueError(f"RoboSeek-Reach-v1 reset options: {key!r} must hold [{b}, {n}] values (one row per "
                                 f"env reset), got shape {list(value.shape)}")
            out.append(value.reshape(b, n))
        if not bool((out[1].norm(dim=-1) > 1e-6).all()):
            raise ValueError("RoboSeek-Reach-v1 reset options: 'keypoint_quat' holds a zero quaternion")
        return out[0], out[1]

    def _randomize_dynamics(self):
        """New PD gains, joint friction and link masses for every sub-scene (a draw per joint or
        link of each sub-scene's robot, scaled from the agent's nominal values)."""
        r, agent = self.randomization, self.agent
        if not hasattr(self, "_nominal_masses"):
            self._nominal_masses = {lk.name: [o.mass for o in lk._objs] for lk in agent.robot.links}
        k0, d0 = np.broadcast_to(agent.arm_stiffness, (len(agent.arm_joint_names),)), np.broadcast_to(agent.arm_damping, (len(agent.arm_joint_names),))
        f0 = np.broadcast_to(agent.arm_force_limit, (len(agent.arm_joint_names),))
        for j, name in enumerate(agent.arm_joint_names):
            joint = agent.robot.active_joints_map[name]
            for o in joint._objs:
                ks, ds = float(_uniform(r.stiffness_scale, 1)), float(_uniform(r.damping_scale, 1))
                o.set_drive_properties(float(k0[j]) * ks, float(d0[j]) * ds, float(f0[j]), "force")
                o.set_friction(float(_uniform(r.joint_friction, 1)))
        for lk in agent.robot.links:
            for o, m0 in zip(lk._objs, self._nominal_masses[lk.name]):
                if m0 > 0:
                    o.set_mass(m0 * float(_uniform(r.mass_scale, 1)))

    # ------------------------------------------------------------------ stepping
    def _step_action(self, action):
        if action is not None and not isinstance(action, dict):
            a = common.to_tensor(action, device=self.device).float()
            if a.ndim == 1:
                a = a[None].expand(self.num_envs, -1)
            space = self.agent.single_action_space
            low = common.to_tensor(space.low, device=self.device)
            high = common.to_tensor(space.high, device=self.device)
            self._prev_action = self._last_action.clone()
            self._last_action = torch.clamp(a, low, high)
        return super()._step_action(action)

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        if not self.terminate_on_success:
            terminated = torch.zeros_like(terminated)
        return obs, reward, terminated, truncated, info

    # ------------------------------------------------------------------ state
    def get_state_dict(self):
        """ManiSkill's state dict (the keypoint marker is a kinematic actor, so its pose is under
        ``actors/keypoint``) plus the task's state outside the simulator under ``task``: the last
        two actions applied (``last_action`` is observed as ``prev_action``; both feed the
        action-rate reward), [num_envs, action_dim] float tensors like the simulator's entries,
        so RecordEpisode stores them and ``replay_trajectory --use-env-states`` restores them."""
        state = super().get_state_dict()
        state["task"] = {"last_action": self._last_action.clone(), "prev_action": self._prev_action.clone()}
        return state

    def set_state_dict(self, state: dict, env_idx: torch.Tensor = None):
        """Restores the simulator (ManiSkill's part) and the task state under ``task``. Leaves
        may be batched [b, D] or, as the trajectory tools index a single-env trajectory,
        unbatched [D], numpy or torch; with ``env_idx`` they hold either those envs' rows or all
        envs'. A state without ``task`` (one recorded before it was kept, or rebuilt from a flat
        vector by ManiSkill's ``set_state``, which knows only actors and articulations) leaves
        the actions as they are."""
        super().set_state_dict(state, env_idx)
        task = state.get("task")
        if task is None:
            return
        idx = (torch.arange(self.num_envs, device=self.device) if env_idx is None
               else common.to_tensor(env_idx, device=self.device).long().reshape(-1))
        for key, attr in (("last_action", "_last_action"), ("prev_action", "_prev_action")):
            buf = getattr(self, attr)
            value = common.to_tensor(task[key], device=self.device).float()
            if value.ndim == 1:
                value = value[None]
            if value.shape[0] == self.num_envs and len(idx) != self.num_envs:
                value = value[idx]
            if value.shape[-1] != buf.shape[1]:
                # recorded under another control mode (replay with --use-first-env-state and a
                # control mode conversion): its actions mean nothing in this one
                value = torch.zeros(value.shape[0], buf.shape[1], device=self.device)
            buf[idx] = value.expand(len(idx), -1)

    # ------------------------------------------------------------------ task
    def evaluate(self) -> dict[str, torch.Tensor]:
        tcp = self.agent.tcp_pose
        key = self.keypoint.pose
        terms = reach_reward_terms(
            tcp.p, tcp.q, key.p, key.q, self._last_action, self._prev_action, self.agent.arm_qvel
        )
        pos_err, rot_err = terms["dist"], terms["ori_err"]
        success = (pos_err <= self.success_pos_tol) & (rot_err <= self.success_rot_tol)
        info = {"success": success, "position_error": pos_err, "orientation_error": rot_err}
        info.update({f"reward/{k}": v for k, v in terms.items()})
        return info

    def _get_obs_extra(self, info: dict):
        q = self.agent.arm_qpos
        return dict(
            joint_sin=torch.sin(q),
            joint_cos=torch.cos(q),
            prev_action=self._last_action.clone(),
            keypoint_pose=self.keypoint.pose.raw_pose,
            tcp_pose=self.agent.tcp_pose.raw_pose,
        )

    def compute_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        terms = {k.split("/", 1)[1]: v for k, v in info.items() if k.startswith("reward/")}
        return reach_reward(terms, self.reward_weights)

    def compute_normalized_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        return self.compute_dense_reward(obs, action, info) / self.reward_weights.max_reward

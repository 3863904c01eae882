"""Common parts of the project's ManiSkill agents: controllers, the TCP, grasp checks."""

from __future__ import annotations

from copy import deepcopy

import numpy as np
import torch
from mani_skill.agents.base_agent import BaseAgent
from mani_skill.agents.controllers import (
    PDEEPoseControllerConfig,
    PDJointPosControllerConfig,
    PDJointPosMimicControllerConfig,
    deepcopy_dict,
)
from mani_skill.utils import common, sapien_utils
from mani_skill.utils.structs.pose import Pose

from roboseek_ms.agents.urdf_builder import ensure_robot_files

CONTROL_FREQ = 20  # Hz, the paper's control rate


class RoboSeekAgent(BaseAgent):
    """An arm with a two-finger gripper, its TCP link named ``tcp``.

    Subclasses set the joint names, per-joint PD gains (``arm_stiffness``/``arm_damping``),
    ``arm_force_limit`` (from the facts' efforts), ``arm_delta_limit`` (largest joint step per
    20 Hz control step, from the facts' velocity limits) and the gripper's joints and range.
    """

    arm_joint_names: list[str] = []
    gripper_joint_names: list[str] = []  # [driven, mimic]
    gripper_mimic_multiplier: float = 1.0
    gripper_open: float = 0.0  # joint value of the driven finger when fully open
    gripper_closed: float = 0.0  # target when closed; below the contact value to squeeze
    ee_link_name = "tcp"
    finger_link_names: list[str] = []
    finger_open_dirs: list[tuple[int, float]] = []  # (axis of the finger link frame, sign)
    flange_link_name = ""

    arm_stiffness: np.ndarray
    arm_damping: np.ndarray
    arm_force_limit: np.ndarray
    arm_delta_limit: np.ndarray
    gripper_stiffness = 1e3
    gripper_damping = 1e2
    gripper_force_limit = 100.0

    disable_self_collisions = True  # the capsule shells of neighbouring links overlap by design

    @property
    def urdf_path(self) -> str:  # generated on first use (see urdf_builder)
        return ensure_robot_files(self.uid)

    @property
    def kinematics_urdf_path(self) -> str:
        """The URDF without collision shapes, for ManiSkill's IK (pinocchio knows no capsules)."""
        return ensure_robot_files(self.uid, "kinematics")

    @property
    def _controller_configs(self):
        common_kw = dict(stiffness=self.arm_stiffness, damping=self.arm_damping, force_limit=self.arm_force_limit)
        arm_pd_joint_pos = PDJointPosControllerConfig(
            self.arm_joint_names, lower=None, upper=None, normalize_action=False, **common_kw
        )
        arm_pd_joint_delta_pos = PDJointPosControllerConfig(
            self.arm_joint_names, lower=-self.arm_delta_limit, upper=self.arm_delta_limit, use_delta=True, **common_kw
        )
        arm_pd_ee_delta_pose = PDEEPoseControllerConfig(
            joint_names=self.arm_joint_names, pos_lower=-0.05, pos_upper=0.05, rot_lower=-0.1, rot_upper=0.1,
            ee_link=self.ee_link_name, urdf_path=self.kinematics_urdf_path, **common_kw,
        )
        arm_pd_ee_pose = PDEEPoseControllerConfig(
            joint_names=self.arm_joint_names, pos_lower=-2.0, pos_upper=2.0, rot_lower=-np.pi, rot_upper=np.pi,
            ee_link=self.ee_link_name,
            urdf_path=self.kinematics_urdf_path, use_delta=False, normalize_action=False, **common_kw,
        )
        driven, mimic = self.gripper_joint_names
        gripper = PDJointPosMimicControllerConfig(
            self.gripper_joint_names,
            lower=self.gripper_closed,
            upper=self.gripper_open,
            stiffness=self.gripper_stiffness,
            damping=self.gripper_damping,
            force_limit=self.gripper_force_limit,
            mimic={mimic: {"joint": driven, "multiplier": self.gripper_mimic_multiplier}},
        )
        # normalised gripper action: -1 closed, +1 open (ManiSkill's convention)
        configs = dict(
            pd_joint_delta_pos=dict(arm=arm_pd_joint_delta_pos, gripper=gripper),
            pd_joint_pos=dict(arm=arm_pd_joint_pos, gripper=deepcopy(gripper)),
            pd_ee_delta_pose=dict(arm=arm_pd_ee_delta_pose, gripper=deepcopy(gripper)),
            pd_ee_pose=dict(arm=arm_pd_ee_pose, gripper=deepcopy(gripper)),
        )
        return deepcopy_dict(configs)

    def _after_init(self):
        links = self.robot.get_links()
        self.tcp = sapien_utils.get_obj_by_name(links, self.ee_link_name)
        self.flange = sapien_utils.get_obj_by_name(links, self.flange_link_name)
        self.finger_links = [sapien_utils.get_obj_by_name(links, n) for n in self.finger_link_names]
        self.arm_joint_indices = torch.tensor(
            [self.robot.active_joints_map[n].active_index[0] for n in self.arm_joint_names], device=self.device
        )

    @property
    def tcp_pose(self) -> Pose:
        return self.tcp.pose

    @property
    def arm_qpos(self) -> torch.Tensor:
        return self.robot.get_qpos()[:, self.arm_joint_indices]

    @property
    def arm_qvel(self) -> torch.Tensor:
        return self.robot.get_qvel()[:, self.arm_joint_indices]

    def is_grasping(self, object, min_force: float = 0.5, max_angle: float = 85.0) -> torch.Tensor:
        """Both fingers push on ``object`` with at least ``min_force`` N, within ``max_angle`` of
        the closing direction."""
        flags = []
        for link, (axis, sign) in zip(self.finger_links, self.finger_open_dirs):
            forces = self.scene.get_pairwise_contact_forces(link, object)
            # an object held between the fingers pushes each finger in its opening direction
            opening = sign * link.pose.to_transformation_matrix()[..., :3, axis]
            angle = common.compute_angle_between(opening, forces)
            flags.append((torch.linalg.norm(forces, axis=1) >= min_force) & (torch.rad2deg(angle) <= max_angle))
        return flags[0] & flags[1]

    def is_static(self, threshold: float = 0.2) -> torch.Tensor:
        return torch.max(torch.abs(self.arm_qvel), 1)[0] <= threshold

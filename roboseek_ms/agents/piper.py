"""AgileX Piper 6-DoF with its two prismatic fingers, as a ManiSkill agent."""

from __future__ import annotations

import numpy as np
import sapien
from mani_skill.agents.base_agent import Keyframe
from mani_skill.agents.registration import register_agent

from roboseek_ms.agents import facts as F
from roboseek_ms.agents.base import CONTROL_FREQ, RoboSeekAgent

_ARM = [j for j in F.PIPER_JOINTS if j.name in {f"joint{i}" for i in range(1, 7)}]


@register_agent()
class Piper(RoboSeekAgent):
    """AgileX Piper (v2 kinematics). One gripper action drives ``joint7``; ``joint8`` mimics it
    with multiplier -1 (URDF mimic tags are ignored by SAPIEN, so a mimic controller couples
    them). Fingers touch at 0 and open to 70 mm. The TCP link ``tcp`` lies on the fingertip plane
    (0.1358 m along ``gripper_base`` z)."""

    uid = "piper"


    urdf_config = dict(
        _materials=dict(gripper=dict(static_friction=2.0, dynamic_friction=2.0, restitution=0.0)),
        link=dict(
            link7=dict(material="gripper", patch_radius=0.1, min_patch_radius=0.1),
            link8=dict(material="gripper", patch_radius=0.1, min_patch_radius=0.1),
        ),
    )

    arm_joint_names = [f"joint{i}" for i in range(1, 7)]
    gripper_joint_names = ["joint7", "joint8"]
    gripper_mimic_multiplier = -1.0
    gripper_open = 0.035
    gripper_closed = -0.003
    finger_link_names = ["link7", "link8"]
    finger_open_dirs = [(2, 1.0), (2, 1.0)]
    flange_link_name = "link6"

    arm_stiffness = np.array([800.0, 800.0, 600.0, 100.0, 100.0, 50.0])
    arm_damping = np.array([30.0, 45.0, 25.0, 2.0, 2.0, 0.8])
    arm_force_limit = np.array([j.effort for j in _ARM])
    # the facts allow 5 rad/s (3 for joint 6); steps are capped at 0.1 rad per 20 Hz period
    arm_delta_limit = np.minimum(np.array([j.velocity for j in _ARM]) / CONTROL_FREQ, 0.1)
    gripper_stiffness = 1e3
    gripper_damping = 30.0
    gripper_force_limit = 10.0  # N, the facts' finger effort

    keyframes = dict(
        # fingertips 0.24 m in front of the base, 0.14 m above it, approach tilted 0.5 rad
        # forward from straight down, fingers open
        rest=Keyframe(qpos=np.array([0.0, 1.014, -0.663, 0.0, 0.807, 0.0, 0.035, -0.035]), pose=sapien.Pose()),
        zero=Keyframe(qpos=np.zeros(8), pose=sapien.Pose()),
    )

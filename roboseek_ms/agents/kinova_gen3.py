"""Kinova Gen3 7-DoF with a simplified Robotiq 2F-85 parallel jaw, as a ManiSkill agent."""

from __future__ import annotations

import numpy as np
import sapien
from mani_skill.agents.base_agent import Keyframe
from mani_skill.agents.registration import register_agent

from roboseek_ms.agents import facts as F
from roboseek_ms.agents.base import CONTROL_FREQ, RoboSeekAgent
from roboseek_ms.agents.urdf_builder import GEN3_FINGER_UPPER


@register_agent()
class KinovaGen3(RoboSeekAgent):
    """Gen3 7-DoF arm (vision bracelet) on its standard base mount, 2F-85-style gripper.

    The gripper is a parallel jaw with the 2F-85's 85 mm stroke and pad size: two prismatic
    fingers, one action (``left_finger_joint`` drives, ``right_finger_joint`` mimics). The TCP
    link ``tcp`` sits between the finger pads (z along the approach, y along the closing).
    """

    uid = "kinova_gen3"


    urdf_config = dict(
        _materials=dict(gripper=dict(static_friction=2.0, dynamic_friction=2.0, restitution=0.0)),
        link=dict(
            left_inner_finger=dict(material="gripper", patch_radius=0.1, min_patch_radius=0.1),
            right_inner_finger=dict(material="gripper", patch_radius=0.1, min_patch_radius=0.1),
        ),
    )

    arm_joint_names = [f"joint_{i}" for i in range(1, 8)]
    gripper_joint_names = ["left_finger_joint", "right_finger_joint"]
    gripper_mimic_multiplier = 1.0
    gripper_open = GEN3_FINGER_UPPER
    gripper_closed = -0.005  # below contact, so that a held object is squeezed
    finger_link_names = ["left_inner_finger", "right_inner_finger"]
    finger_open_dirs = [(1, -1.0), (1, 1.0)]
    flange_link_name = "end_effector_link"

    # Per-joint PD gains: damping near critical for each joint's reflected inertia, so that a step
    # settles without overshoot (tests/test_agents.py::test_step_response); forces from the facts.
    arm_stiffness = np.array([1000.0, 1000.0, 500.0, 700.0, 200.0, 200.0, 100.0])
    arm_damping = np.array([65.0, 60.0, 32.0, 32.0, 6.0, 6.0, 1.8])
    arm_force_limit = np.array([j.effort for j in F.GEN3_ARM_JOINTS if j.type != "fixed"])
    # largest joint step per control step: the facts' velocity limit over one 20 Hz period
    arm_delta_limit = np.array([j.velocity for j in F.GEN3_ARM_JOINTS if j.type != "fixed"]) / CONTROL_FREQ
    gripper_stiffness = 1e3
    gripper_damping = 60.0
    gripper_force_limit = F.ROBOTIQ_2F85_GRIP_FORCE

    keyframes = dict(
        # gripper pointing down, 0.45 m in front of the base and 0.25 m above it, fingers open
        rest=Keyframe(
            qpos=np.array([0.0024, 0.3946, 3.1424, -1.5867, -0.0003, -1.1603, 1.5733, GEN3_FINGER_UPPER, GEN3_FINGER_UPPER]),
            pose=sapien.Pose(),
        ),
        # Kinova's "Home" position (0, 15, 180, 230, 0, 55, 90 degrees)
        home=Keyframe(
            qpos=np.array([0.0, 0.2618, np.pi, -2.2689, 0.0, 0.9599, np.pi / 2, GEN3_FINGER_UPPER, GEN3_FINGER_UPPER]),
            pose=sapien.Pose(),
        ),
    )

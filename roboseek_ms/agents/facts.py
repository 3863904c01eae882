"""Kinematic and inertial facts of the two robots, as numbers.

The numbers carry over from the public robot descriptions; the geometry of the project's robots is
its own (see ``urdf_builder.py``). Sources:

* Kinova Gen3 7-DoF: ``Kinovarobotics/ros_kortex`` (noetic-devel, commit 6cd75d4, BSD-3-Clause),
  ``kortex_description/arms/gen3/7dof/urdf/gen3_macro.xacro`` with the vision bracelet, and the
  Robotiq 2F-85 mount ``gripper_base_joint`` (xyz 0, rpy 0 0 1.57) added by Kinova in
  ``grippers/robotiq_2f_85/urdf/robotiq_arg2f.xacro``. Joint-2/4/6 limits are the User Guide values
  (+-2.24, +-2.57, +-2.09 rad) that ros2_kortex also adopted in 2024-10.
* AgileX Piper: the v2 description of ``agilexrobotics`` (piper_isaac_sim), whose zero pose matches
  piper_sdk's DH with ``dh_is_offset=1`` (MIT). Two known defects of that file are corrected here:
  the joint-1 upper limit 2.168 is a digit swap of 2.618 (150 degrees, as in every other Piper
  description and the SDK), and the finger inertia ``iyy=-1.13e-6`` (not positive definite, which
  SAPIEN refuses) is replaced by the 7.81e-6 of a later revision of the same file.

Conventions (URDF): ``origin_xyz``/``origin_rpy`` give the joint frame in the parent link frame,
``R = Rz(yaw) Ry(pitch) Rx(roll)``; SI units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class JointFact:
    name: str
    type: str  # "revolute" | "continuous" | "prismatic" | "fixed"
    parent: str
    child: str
    origin_xyz: tuple[float, float, float]
    origin_rpy: tuple[float, float, float]
    axis: tuple[float, float, float] | None
    lower: float | None
    upper: float | None
    velocity: float | None
    effort: float | None


@dataclass(frozen=True)
class InertialFact:
    mass: float
    com_xyz: tuple[float, float, float]
    com_rpy: tuple[float, float, float]
    inertia: tuple[float, float, float, float, float, float]  # ixx ixy ixz iyy iyz izz


# --------------------------------------------------------------------------------------------- #
# Kinova Gen3 7-DoF (vision bracelet)
# --------------------------------------------------------------------------------------------- #
GEN3_ARM_JOINTS = (
    JointFact("joint_1", "continuous", "base_link", "shoulder_link", (0.0, 0.0, 0.15643), (3.1416, 2.7629e-18, -4.9305e-36), (0.0, 0.0, 1.0), None, None, 1.3963, 39.0),
    JointFact("joint_2", "revolute", "shoulder_link", "half_arm_1_link", (0.0, 0.005375, -0.12838), (1.5708, 2.1343e-17, -1.1102e-16), (0.0, 0.0, 1.0), -2.24, 2.24, 1.3963, 39.0),
    JointFact("joint_3", "continuous", "half_arm_1_link", "half_arm_2_link", (0.0, -0.21038, -0.006375), (-1.5708, 1.2326e-32, -2.9122e-16), (0.0, 0.0, 1.0), None, None, 1.3963, 39.0),
    JointFact("joint_4", "revolute", "half_arm_2_link", "forearm_link", (0.0, 0.006375, -0.21038), (1.5708, -6.6954e-17, -1.6653e-16), (0.0, 0.0, 1.0), -2.57, 2.57, 1.3963, 39.0),
    JointFact("joint_5", "continuous", "forearm_link", "spherical_wrist_1_link", (0.0, -0.20843, -0.006375), (-1.5708, 2.2204e-16, -6.373e-17), (0.0, 0.0, 1.0), None, None, 1.2218, 9.0),
    JointFact("joint_6", "revolute", "spherical_wrist_1_link", "spherical_wrist_2_link", (0.0, 0.00017505, -0.10593), (1.5708, 9.2076e-28, -8.2157e-15), (0.0, 0.0, 1.0), -2.09, 2.09, 1.2218, 9.0),
    JointFact("joint_7", "continuous", "spherical_wrist_2_link", "bracelet_link", (0.0, -0.10593, -0.00017505), (-1.5708, -5.5511e-17, 9.6396e-17), (0.0, 0.0, 1.0), None, None, 1.2218, 9.0),
    JointFact("end_effector", "fixed", "bracelet_link", "end_effector_link", (0.0, 0.0, -0.0615250000000001), (3.14159265358979, 1.09937075168372e-32, 0.0), None, None, None, None, None),
)
# Kinova mounts the 2F-85 straight on the tool interface, turned 1.57 rad (copied as is, not pi/2).
GEN3_GRIPPER_MOUNT = JointFact("gripper_base_joint", "fixed", "end_effector_link", "robotiq_arg2f_base_link", (0.0, 0.0, 0.0), (0.0, 0.0, 1.57), None, None, None, None, None)

# The continuous joints (1, 3, 5, 7) turn without end on the real arm; the simulated ones get finite
# bounds of one full turn each way (+-2*pi), so that targets and randomisation stay bounded.
GEN3_CONTINUOUS_BOUND = 2.0 * math.pi

GEN3_INERTIALS = {
    "base_link": InertialFact(1.697, (-0.000648, -0.000166, 0.084487), (0.0, 0.0, 0.0), (0.004622, 9e-06, 6e-05, 0.004495, 9e-06, 0.002079)),
    "shoulder_link": InertialFact(1.3773, (-2.3e-05, -0.010364, -0.07336), (0.0, 0.0, 0.0), (0.00457, 1e-06, 2e-06, 0.004831, 0.000448, 0.001409)),
    "half_arm_1_link": InertialFact(1.1636, (-4.4e-05, -0.09958, -0.013278), (0.0, 0.0, 0.0), (0.011088, 5e-06, 0.0, 0.001072, -0.000691, 0.011255)),
    "half_arm_2_link": InertialFact(1.1636, (-4.4e-05, -0.006641, -0.117892), (0.0, 0.0, 0.0), (0.010932, 0.0, -7e-06, 0.011127, 0.000606, 0.001043)),
    "forearm_link": InertialFact(0.9302, (-1.8e-05, -0.075478, -0.015006), (0.0, 0.0, 0.0), (0.008147, -1e-06, 0.0, 0.000631, -0.0005, 0.008316)),
    "spherical_wrist_1_link": InertialFact(0.6781, (1e-06, -0.009432, -0.063883), (0.0, 0.0, 0.0), (0.001596, 0.0, 0.0, 0.001607, 0.000256, 0.000399)),
    "spherical_wrist_2_link": InertialFact(0.6781, (1e-06, -0.045483, -0.00965), (0.0, 0.0, 0.0), (0.001641, 0.0, 0.0, 0.00041, -0.000278, 0.001641)),
    "bracelet_link": InertialFact(0.5, (0.000281, 0.011402, -0.029798), (0.0, 0.0, 0.0), (0.000587, 3e-06, 3e-06, 0.000369, -0.000118, 0.000609)),
    "robotiq_arg2f_base_link": InertialFact(0.22652, (8.625e-08, -4.6583e-06, 0.03145), (0.0, 0.0, 0.0), (0.00020005, -4.2442e-10, -2.9069e-10, 0.00017832, -3.4402e-08, 0.00013478)),
}

# Robotiq 2F-85 facts used by the simplified parallel jaw (ROS-Industrial robotiq_arg2f_85 model):
# 85 mm stroke; finger-pad centre 0.130324 m along the base's z at the open pose, 46.18 mm off axis;
# one finger chain (outer knuckle + outer finger + inner finger + inner knuckle) weighs 0.0687 kg.
ROBOTIQ_2F85_STROKE = 0.085
ROBOTIQ_2F85_PAD_CENTER_Z = 0.130324
ROBOTIQ_2F85_FINGER_MASS = 0.00853198 + 0.02261424 + 0.01040031 + 0.02711773
ROBOTIQ_2F85_PAD_SIZE = (0.022, 0.007, 0.038)  # width (x), thickness (y), length (z), metres
ROBOTIQ_2F85_GRIP_FORCE = 235.0 / 2  # N per finger; the 2F-85 grips with 20-235 N

# --------------------------------------------------------------------------------------------- #
# AgileX Piper (v2)
# --------------------------------------------------------------------------------------------- #
PIPER_JOINTS = (
    JointFact("joint1", "revolute", "base_link", "link1", (0.0, 0.0, 0.123), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), -2.618, 2.618, 5.0, 100.0),
    JointFact("joint2", "revolute", "link1", "link2", (0.0, 0.0, 0.0), (1.5708, -0.1359, -3.1416), (0.0, 0.0, 1.0), 0.0, 3.14, 5.0, 100.0),
    JointFact("joint3", "revolute", "link2", "link3", (0.28503, 0.0, 0.0), (0.0, 0.0, -1.7939), (0.0, 0.0, 1.0), -2.967, 0.0, 5.0, 100.0),
    JointFact("joint4", "revolute", "link3", "link4", (-0.021984, -0.25075, 0.0), (1.5708, 0.0, 0.0), (0.0, 0.0, 1.0), -1.745, 1.745, 5.0, 100.0),
    JointFact("joint5", "revolute", "link4", "link5", (0.0, 0.0, 0.0), (-1.5708, 0.0, 0.0), (0.0, 0.0, 1.0), -1.22, 1.22, 5.0, 100.0),
    JointFact("joint6", "revolute", "link5", "link6", (8.8259e-05, -0.091, 0.0), (1.5708, 0.0, 0.0), (0.0, 0.0, 1.0), -2.0944, 2.0944, 3.0, 100.0),
    JointFact("joint6_to_gripper_base", "fixed", "link6", "gripper_base", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), None, None, None, None, None),
    JointFact("joint7", "prismatic", "gripper_base", "link7", (0.0, 0.0, 0.1358), (1.5708, 0.0, 0.0), (0.0, 0.0, 1.0), 0.0, 0.035, 1.0, 10.0),
    JointFact("joint8", "prismatic", "gripper_base", "link8", (0.0, 0.0, 0.1358), (1.5708, 0.0, -3.1416), (0.0, 0.0, -1.0), -0.035, 0.0, 1.0, 10.0),
)
PIPER_FINGERTIP_Z = 0.1358  # fingertip plane along gripper_base z (finger meshes end there)
PIPER_FINGER_BBOX = ((-0.028, -0.0765, 0.0), (0.028, 0.0, 0.0265))  # in the link7/link8 frame

PIPER_INERTIALS = {
    "base_link": InertialFact(1.02, (-0.00473641164191482, 2.56829134630247e-05, 0.041451518036016), (0.0, 0.0, 0.0), (0.00267433, -7.3e-07, -0.00017389, 0.00282612, 4e-07, 0.00089624)),
    "link1": InertialFact(0.71, (0.000121504734057468, 0.000104632162460536, -0.00438597309559853), (0.0, 0.0, 0.0), (0.00048916, -3.6e-07, -2.24e-06, 0.00040472, -2.42e-06, 0.00043982)),
    "link2": InertialFact(1.17, (0.198666145229743, -0.010926924140076, 0.00142121714502687), (0.0, 0.0, 0.0), (0.00116918, -0.00180037, 0.00025146, 0.06785384, -4.55e-06, 0.06774489)),
    "link3": InertialFact(0.5, (-0.0202737662122021, -0.133914995944595, -0.000458682652737356), (0.0, 0.0, 0.0), (0.01361711, 0.00165794, -4.8e-07, 0.00045024, -4.5e-07, 0.01380322)),
    "link4": InertialFact(0.38, (-9.66635791618542e-05, 0.000876064475651083, -0.00496880904640868), (0.0, 0.0, 0.0), (0.00018501, 5.4e-07, 1.2e-06, 0.00018965, -8.41e-06, 0.00015484)),
    "link5": InertialFact(0.383, (-4.10554118924211e-05, -0.0566486692356075, -0.0037205791677906), (0.0, 0.0, 0.0), (0.00166169, 6e-08, -7e-08, 0.0001851, 1.026e-05, 0.00164321)),
    "link6": InertialFact(0.00699089613564366, (-8.82590762930069e-05, 9.0598378529832e-06, -0.002), (0.0, 0.0, 0.0), (5.73015540542155e-07, -1.98305403089247e-22, -7.2791893904596e-23, 5.73015540542155e-07, -3.4146026640245e-24, 1.06738869138926e-06)),
    "gripper_base": InertialFact(0.45, (-0.000183807162235591, 8.05033155577911e-05, 0.0321436689908876), (0.0, 0.0, 0.0), (0.00092934, 3.4e-07, -7.38e-06, 0.00071447, 5e-08, 0.00039442)),
    "link7": InertialFact(0.025, (0.00065123185041968, -0.0491929869131989, 0.00972258769184025), (0.0, 0.0, 0.0), (7.371e-05, -1.13e-06, 2.1e-07, 7.81e-06, -1.372e-05, 7.47e-05)),
    "link8": InertialFact(0.025, (0.000651231850419722, -0.0491929869131991, 0.00972258769184024), (0.0, 0.0, 0.0), (7.371e-05, -1.13e-06, 2.1e-07, 7.81e-06, -1.372e-05, 7.47e-05)),
}

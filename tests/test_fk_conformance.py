"""The simulated robots against the kinematic facts of ../shared/reference/robots.

The reference pose is computed here from the JSON with numpy alone (an independent path from the
project's torch kinematics), and compared with SAPIEN's link poses of the generated URDFs.
"""

import json

import gymnasium as gym
import numpy as np
import pytest
import torch

import roboseek_ms  # noqa: F401
from tests.conftest import require_reference

CASES = {
    # uid: (facts file, flange link)
    "kinova_gen3": ("kinova_gen3_kinematics.json", "end_effector_link"),
    "piper": ("piper_kinematics.json", "link6"),
}


def _rpy(r, p, y):
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def _axis_rot(axis, a):
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * kx + (1 - np.cos(a)) * kx @ kx


def reference_fk(joints, tip, q_by_name):
    by_child = {j["child"]: j for j in joints}
    chain = []
    link = tip
    while link in by_child:
        chain.append(by_child[link])
        link = by_child[link]["parent"]
    t = np.eye(4)
    for j in reversed(chain):
        o = np.eye(4)
        o[:3, :3] = _rpy(*j["origin_rpy"])
        o[:3, 3] = j["origin_xyz"]
        t = t @ o
        m = np.eye(4)
        if j["type"] in ("revolute", "continuous"):
            m[:3, :3] = _axis_rot(j["axis"], q_by_name[j["name"]])
        elif j["type"] == "prismatic":
            m[:3, 3] = np.asarray(j["axis"]) * q_by_name[j["name"]]
        t = t @ m
    return t


def _rotation_angle(ra, rb):
    c = (np.trace(ra.T @ rb) - 1) / 2
    return float(np.arccos(np.clip(c, -1, 1)))


@pytest.mark.parametrize("uid", list(CASES))
def test_flange_matches_kinematic_facts_for_200_configurations(uid):
    fname, flange = CASES[uid]
    facts = json.loads(require_reference(fname).read_text())
    joints = facts["models"][facts["primary_model"]]["joints"]
    env = gym.make("RoboSeek-Reach-v1", robot_uids=uid, obs_mode="state")
    try:
        env.reset(seed=0)
        agent = env.unwrapped.agent
        robot = agent.robot
        names = [j.name for j in robot.get_active_joints()]
        limits = robot.get_qlimits()[0].numpy()
        link = next(lk for lk in robot.get_links() if lk.name == flange)
        rng = np.random.default_rng(0)
        worst_pos = worst_rot = 0.0
        for _ in range(200):
            q = rng.uniform(limits[:, 0], limits[:, 1])
            robot.set_qpos(torch.as_tensor(q[None], dtype=torch.float32))
            pose = link.pose.to_transformation_matrix()[0].numpy()
            ref = reference_fk(joints, flange, dict(zip(names, q)))
            worst_pos = max(worst_pos, float(np.linalg.norm(pose[:3, 3] - ref[:3, 3])))
            worst_rot = max(worst_rot, _rotation_angle(pose[:3, :3], ref[:3, :3]))
        assert worst_pos < 1e-3, f"{uid}: worst flange position error {worst_pos * 1000:.3f} mm"
        assert worst_rot < 1e-2, f"{uid}: worst flange rotation error {worst_rot:.4f} rad"
    finally:
        env.close()


@pytest.mark.parametrize("uid", list(CASES))
def test_torch_model_matches_simulated_tcp(uid):
    """The project's pure-torch model (used by IK, the demo and the kinematic twin) is the robot."""
    from roboseek_ms.agents.model import robot_model

    model = robot_model(uid)
    env = gym.make("RoboSeek-Reach-v1", robot_uids=uid, obs_mode="state")
    try:
        env.reset(seed=0)
        agent = env.unwrapped.agent
        limits = agent.robot.get_qlimits()[0].numpy()
        rng = np.random.default_rng(1)
        for _ in range(20):
            q = rng.uniform(limits[:, 0], limits[:, 1])
            agent.robot.set_qpos(torch.as_tensor(q[None], dtype=torch.float32))
            sim = agent.tcp_pose.to_transformation_matrix()[0].double()
            arm_q = torch.as_tensor(q[agent.arm_joint_indices.numpy()])[None]
            ref = model.chain.forward(arm_q)[0]
            assert torch.linalg.norm(sim[:3, 3] - ref[:3, 3]) < 1e-3
            assert _rotation_angle(sim[:3, :3].numpy(), ref[:3, :3].numpy()) < 1e-2
    finally:
        env.close()

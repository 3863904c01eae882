"""Controllers, gripper coupling and geometry of the two agents in ManiSkill physics."""

import gymnasium as gym
import numpy as np
import pytest
import torch

import roboseek_ms  # noqa: F401
from roboseek_ms.agents import ROBOT_UIDS

CONTROLLERS = ("pd_joint_delta_pos", "pd_joint_pos", "pd_ee_delta_pose", "pd_ee_pose")


def make(uid, control_mode="pd_joint_pos", **kw):
    return gym.make("RoboSeek-Reach-v1", robot_uids=uid, obs_mode="state_dict", control_mode=control_mode,
                    robot_init_qpos_noise=0.0, **kw)


@pytest.mark.parametrize("uid", ROBOT_UIDS)
def test_all_controllers_with_gripper_exist(uid):
    env = make(uid)
    try:
        modes = env.unwrapped.agent.supported_control_modes
        for c in CONTROLLERS:
            assert c in modes, (uid, c)
        n_arm = len(env.unwrapped.agent.arm_joint_names)
        for c in CONTROLLERS:
            env.unwrapped.agent.set_control_mode(c)
            # joint modes: one value per arm joint; ee modes: xyz + axis-angle; plus the gripper
            expected = n_arm + 1 if c.startswith("pd_joint") else 6 + 1
            assert env.unwrapped.agent.action_space.shape[-1] == expected, c
    finally:
        env.close()


def test_unknown_controller_names_the_valid_ones():
    from roboseek_ms.eval.video import make_env

    with pytest.raises(ValueError, match=r"unknown controller 'pd_magic'.*pd_joint_delta_pos"):
        make_env("RoboSeek-Reach-v1", "piper", control_mode="pd_magic")


@pytest.mark.parametrize("uid", ROBOT_UIDS)
def test_step_response_settles_without_oscillation(uid):
    """A 0.1 rad step on each arm joint (towards the middle of its range), sampled at 100 Hz:
    overshoot under 3 %, within 1 mrad of the target after 0.6 s, no sign changes of the error
    after first reaching 90 %."""
    env = make(uid, sim_config=dict(sim_freq=100, control_freq=100))
    try:
        u = env.unwrapped
        agent = u.agent
        for i, name in enumerate(agent.arm_joint_names):
            env.reset(seed=0)
            q0 = agent.arm_qpos[0].clone()
            lo, hi = agent.robot.get_qlimits()[0, agent.arm_joint_indices[i]]
            step = 0.1 if q0[i] < (lo + hi) / 2 else -0.1
            target = q0.clone()
            target[i] += step
            action = torch.cat([target, torch.tensor([1.0])])[None]
            traj = []
            for _ in range(60):
                env.step(action)
                traj.append(float((agent.arm_qpos[0, i] - q0[i]) / step))
            traj = np.array(traj)
            assert traj.max() < 1.03, f"{uid} {name}: overshoot {100 * (traj.max() - 1):.1f}%"
            assert abs(traj[-1] - 1) * 0.1 < 1e-3, f"{uid} {name}: not settled, {traj[-1]:.4f} of the step"
            reached = int(np.argmax(traj >= 0.9))
            err = traj[reached:] - 1
            crossings = np.sum(np.diff(np.sign(err[np.abs(err) > 2e-3])) != 0)
            assert crossings <= 1, f"{uid} {name}: error changes sign {crossings} times (oscillation)"
            others = (agent.arm_qpos[0] - target).abs()
            assert float(others.max()) < 2e-3, f"{uid} {name}: other joints drift {float(others.max()):.4f} rad"
    finally:
        env.close()


@pytest.mark.parametrize("uid,opening", [("kinova_gen3", 0.085), ("piper", 0.070)])
def test_gripper_opens_to_its_stroke_and_fingers_move_opposite(uid, opening):
    env = make(uid)
    try:
        u = env.unwrapped
        agent = u.agent
        env.reset(seed=0)
        hold = agent.arm_qpos[0].clone()

        def finger_gap():
            p = [lk.pose.p[0] for lk in agent.finger_links]
            # distance between the fingers' contact faces, along the TCP's closing axis (y)
            y = agent.tcp_pose.to_transformation_matrix()[0, :3, 1]
            return float(torch.abs(torch.dot(p[0] - p[1], y)))

        for _ in range(20):
            env.step(torch.cat([hold, torch.tensor([1.0])])[None])
        open_gap = finger_gap()
        qpos = agent.robot.get_qpos()[0]
        driven, mimic = (agent.robot.active_joints_map[n].active_index[0] for n in agent.gripper_joint_names)
        assert float(qpos[mimic]) == pytest.approx(agent.gripper_mimic_multiplier * float(qpos[driven]), abs=1e-3)
        for _ in range(20):
            env.step(torch.cat([hold, torch.tensor([-1.0])])[None])
        closed_gap = finger_gap()
        assert open_gap - closed_gap == pytest.approx(opening, abs=2e-3), (open_gap, closed_gap)
    finally:
        env.close()


@pytest.mark.parametrize("uid", ROBOT_UIDS)
def test_ee_delta_pose_moves_the_tcp_along_the_command(uid):
    env = make(uid, control_mode="pd_ee_delta_pose")
    try:
        u = env.unwrapped
        env.reset(seed=0)
        p0 = u.agent.tcp_pose.p[0].clone()
        a = torch.zeros(1, 7)
        a[0, 2] = 1.0  # +z, normalised: 5 cm per step at most
        a[0, 6] = 1.0
        for _ in range(5):
            env.step(a)
        for _ in range(10):
            env.step(torch.cat([torch.zeros(1, 6), torch.ones(1, 1)], 1))
        d = u.agent.tcp_pose.p[0] - p0
        assert float(d[2]) > 0.05, d
        assert float(d[:2].norm()) < 0.5 * float(d[2]), d
    finally:
        env.close()


@pytest.mark.parametrize("uid", ROBOT_UIDS)
def test_joint_limits_are_finite_and_collision_shapes_match_the_urdf(uid):
    import xml.etree.ElementTree as ET

    env = make(uid)
    try:
        agent = env.unwrapped.agent
        limits = agent.robot.get_qlimits()[0]
        assert torch.isfinite(limits).all(), limits
        root = ET.parse(agent.urdf_path).getroot()
        for link in root.findall("link"):
            n_urdf = len(link.findall("collision"))
            sim_link = next(lk for lk in agent.robot.get_links() if lk.name == link.get("name"))
            assert len(sim_link._objs[0].collision_shapes) == n_urdf, link.get("name")
        assert "rest" in agent.keyframes
    finally:
        env.close()


def test_upstream_link_and_joint_names():
    from roboseek_ms.agents.urdf_builder import gen3_spec, piper_spec

    g = gen3_spec()
    gl = {j.child for j in g.joints} | {j.parent for j in g.joints}
    assert {"base_link", "shoulder_link", "half_arm_1_link", "half_arm_2_link", "forearm_link",
            "spherical_wrist_1_link", "spherical_wrist_2_link", "bracelet_link", "end_effector_link", "tcp"} <= gl
    assert [j.name for j in g.joints][:7] == [f"joint_{i}" for i in range(1, 8)]
    p = piper_spec()
    pl = {j.child for j in p.joints} | {j.parent for j in p.joints}
    assert {"base_link", *(f"link{i}" for i in range(1, 9)), "tcp"} <= pl
    assert {f"joint{i}" for i in range(1, 9)} <= {j.name for j in p.joints}

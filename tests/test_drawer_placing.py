"""RoboSeek-DrawerPlacing-v1: both worlds, the five steps, their success predicates on scripted
states, step keypoints, errors and the proxy-real control delay (CPU simulator)."""

import gymnasium as gym
import numpy as np
import pytest
import sapien
import torch

import roboseek_ms  # noqa: F401
from roboseek_ms.reconstruct.package import read_package
from roboseek_ms.tasks.kinova_gen3.drawer_placing import ENV_ID
from roboseek_ms.tasks.steps import TaskStep, step_keypoint_pose
from roboseek_ms.utils.geometry import quat_to_matrix

STEPS = ["grasp_handle", "open_drawer", "grasp_banana", "place_banana", "close_drawer"]


def make(world, **kw):
    return gym.make(ENV_ID, robot_uids="kinova_gen3", obs_mode="state_dict", world=world, sim_backend="physx_cpu", **kw)


@pytest.fixture(scope="module")
def sim_env():
    env = make("library")  # the ground-truth geometry with the sim world's physics
    yield env
    env.close()


@pytest.fixture(scope="module")
def real_env():
    env = make("proxy-real", control_delay=1)  # a fixed latency of one control step (the first stage's spelling)
    yield env
    env.close()


def hold(env):
    """Zero arm deltas, gripper open: holds the arm where it is."""
    a = torch.zeros(env.action_space.shape)
    a[..., -1] = 1.0
    return a


def test_both_worlds_build_reset_and_expose_the_five_steps(sim_env, real_env):
    for env in (sim_env, real_env):
        u = env.unwrapped
        assert u.step_names == STEPS
        assert all(isinstance(s, TaskStep) for s in u.task_steps)
        cabs, bans = [], []
        for seed in (0, 1):
            obs, info = env.reset(seed=seed)
            cabs.append(u.cabinet.pose.raw_pose.clone())
            bans.append(u.banana.pose.raw_pose.clone())
            assert set(obs["extra"]) >= {"tcp_pose", "drawer_opening", "banana_pose", "handle_pose"}
            assert int(info["step_index"][0]) == 0 and not bool(info["success"][0])
            handle, _ = u.keypoint_pose("drawer_cabinet", "handle")
            assert 0.65 < float(handle[0, 0]) < 0.71 and abs(float(handle[0, 1])) < 0.05
            # open, the handle stays where the Gen3 can still back away from it and turn (>= 0.5 m)
            opened, _ = u.keypoint_pose("drawer_cabinet", "handle_open")
            assert 0.5 < float(opened[0, 0]) < float(handle[0, 0]) - 0.14
            assert float(handle[0, 0]) < float(u.cabinet.pose.p[0, 0])  # the front faces the robot
        assert not torch.allclose(cabs[0], cabs[1]) and not torch.allclose(bans[0], bans[1])
        env.reset(seed=0)
        assert torch.allclose(u.cabinet.pose.raw_pose, cabs[0]), "placements are not seeded"
    assert sim_env.unwrapped.world_params["robot_gap"]["latency_steps"] == (0, 0)
    wp = real_env.unwrapped.world_params
    assert wp["world"] == "proxy-real" and wp["robot_gap"]["latency_steps"] == (1, 1)
    assert wp["robot_gap"]["encoder_noise"] > 0 and wp["robot_gap"]["depth_noise_coeff"] > 0
    assert set(wp["physics"]) >= {"friction_scale", "mass_scale", "joint_damping_scale", "pd_gain_scale"}


def test_task_camera_gives_rgb_and_depth(sim_env):
    sim_env.reset(seed=0)
    im = sim_env.unwrapped.task_camera_images()
    assert im["rgb"].shape == (1, 240, 320, 3) and im["rgb"].dtype == torch.uint8
    assert im["depth"].shape == (1, 240, 320) and im["depth"].dtype == torch.float32
    d = im["depth"][0]
    assert float(d.max()) > 0.2 and float((d > 0).float().mean()) > 0.9
    assert im["rgb"][0].float().std() > 5  # not a blank image


def test_success_predicates_on_scripted_states(sim_env):
    env = sim_env
    u = env.unwrapped
    env.reset(seed=2)
    info = u.get_info()
    assert not bool(info["step_success/open_drawer"][0]) and not bool(info["success"][0])
    assert not bool(info["banana_in_drawer"][0])  # the banana on the table

    u.set_drawer_opening(0.16)
    info = u.get_info()
    assert bool(info["step_success/open_drawer"][0]) and abs(float(info["drawer_opening"][0]) - 0.16) < 1e-4
    assert not bool(info["step_success/close_drawer"][0]) and not bool(info["success"][0])

    # the banana into the open drawer's tray, lying on its floor
    inside, _ = u.keypoint_pose("drawer_cabinet", "inside")
    grasp_off = torch.as_tensor(read_package(u.package_dirs["banana"])["keypoints"]["grasp"]["position"], dtype=torch.float32)
    p = inside[0] - grasp_off + torch.tensor([0.0, 0.0, 0.0])
    u.banana.set_pose(sapien.Pose(p.tolist(), u.drawer_link.pose.q[0].tolist()))
    info = u.get_info()
    assert bool(info["banana_in_drawer"][0]) and bool(info["step_success/place_banana"][0])
    assert not bool(info["success"][0]), "the drawer is still open"
    for _ in range(5):  # it stays in the tray under physics
        env.step(hold(env))
    assert bool(u.get_info()["banana_in_drawer"][0])

    u.set_drawer_opening(0.0, carry_banana=True)
    info = u.get_info()
    assert bool(info["banana_in_drawer"][0]) and bool(info["step_success/close_drawer"][0])
    assert bool(info["success"][0])

    # the banana back on the table beside the closed drawer: no success
    u.banana.set_pose(sapien.Pose([0.45, -0.33, 0.002]))
    info = u.get_info()
    assert not bool(info["banana_in_drawer"][0]) and bool(info["step_success/close_drawer"][0])
    assert not bool(info["success"][0])


def test_step_index_advances_and_dense_reward_grows_with_it(sim_env):
    env = sim_env
    u = env.unwrapped
    env.reset(seed=3)
    r0 = float(u.compute_dense_reward(None, None, u.get_info())[0])
    u.step_index[:] = 1  # grasp_handle done: now the opening counts
    u.set_drawer_opening(0.16)
    info = u.get_info()
    assert int(info["step_index"][0]) == 2, "open_drawer held: the index moves on"
    r2 = float(u.compute_dense_reward(None, None, info)[0])
    assert r2 > r0 + 1.0


def test_step_keypoint_follows_the_drawer_link(sim_env):
    env = sim_env
    u = env.unwrapped
    env.reset(seed=4)
    kp = read_package(u.package_dirs["drawer_cabinet"])["keypoints"]["handle"]
    step = u.step_by_name("grasp_handle")
    assert step.keypoint == "handle" and step.object == "drawer_cabinet" and step.gripper == "open_then_close"

    def by_hand():
        link = u.cabinet.links_map[kp["link"]].pose.sp  # sub-scene 0 as a sapien.Pose
        return link * sapien.Pose(kp["position"], kp["orientation"])

    for opening in (0.0, 0.1):
        u.set_drawer_opening(opening)
        pos, quat = step_keypoint_pose(env, step)
        ref = by_hand()
        assert pos.shape == (1, 3) and quat.shape == (1, 4)
        np.testing.assert_allclose(pos[0].numpy(), ref.p, atol=1e-5)
        assert abs(abs(float(np.dot(quat[0].numpy(), ref.q))) - 1) < 1e-5
    u.set_drawer_opening(0.0)
    closed, _ = step_keypoint_pose(env, "grasp_handle")
    u.set_drawer_opening(0.1)
    opened, _ = step_keypoint_pose(env, "grasp_handle")
    axis = u.cabinet.pose.to_transformation_matrix()[0, :3, :3] @ torch.tensor([-1.0, 0.0, 0.0])
    np.testing.assert_allclose((opened - closed)[0].numpy(), (0.1 * axis).numpy(), atol=1e-4)
    # open_drawer's target: where the handle gets at the target opening, whatever the opening now
    target, _ = step_keypoint_pose(env, "open_drawer")
    np.testing.assert_allclose(target[0].numpy(), (closed[0] + u.drawer_target * axis).numpy(), atol=1e-4)
    u.set_drawer_opening(u.drawer_target)
    now, _ = step_keypoint_pose(env, "grasp_handle")
    np.testing.assert_allclose(now[0].numpy(), target[0].numpy(), atol=1e-4)
    # close_drawer's target: the front face where it is when closed, above the handle, TCP down
    front, fq = step_keypoint_pose(env, "close_drawer")
    depth = -kp["position"][0]  # the handle stands out of the front face (the drawer frame's x = 0)
    np.testing.assert_allclose(front[0].numpy(), (closed[0] - depth * axis + torch.tensor([0, 0, u.PUSH_HEIGHT])).numpy(),
                               atol=1e-4)
    assert float(quat_to_matrix(fq)[0, 2, 2]) < -0.99, "the TCP points down"
    above, _ = step_keypoint_pose(env, "place_banana")
    inside, _ = u.keypoint_pose("drawer_cabinet", "inside")
    assert float(above[0, 2]) > float(inside[0, 2]) + 0.05


def test_unknown_names_and_other_robots_raise_clear_errors(sim_env):
    u = sim_env.unwrapped
    with pytest.raises(KeyError, match=r"unknown step 'open_oven'.*grasp_handle.*close_drawer"):
        u.step_by_name("open_oven")
    with pytest.raises(KeyError, match=r"unknown keypoint 'knob'.*handle.*inside"):
        u.keypoint_pose("drawer_cabinet", "knob")
    with pytest.raises(KeyError, match=r"unknown object 'oven'.*drawer_cabinet.*banana"):
        u.keypoint_pose("oven", "handle")
    with pytest.raises(ValueError, match=r"runs on \['kinova_gen3'\].*'piper'"):
        gym.make(ENV_ID, robot_uids="piper", obs_mode="state_dict", sim_backend="physx_cpu")
    with pytest.raises(ValueError, match=r"unknown world 'real'.*proxy-real"):
        make("real")
    with pytest.raises(ValueError, match="gripper 'squeeze'"):
        TaskStep("x", "banana", "grasp", "squeeze", reward=lambda e: 0, success=lambda e: 0)


def test_proxy_real_applies_actions_one_step_late(sim_env, real_env):
    moved = {}
    for name, env in (("sim", sim_env), ("proxy-real", real_env)):
        env.reset(seed=0)
        arm = env.unwrapped.agent.controller.controllers["arm"]
        t0 = arm._target_qpos.clone()
        a = hold(env)
        a[..., 0] = 1.0  # the largest step of joint 1 (normalised delta)
        env.step(a)
        t1 = arm._target_qpos.clone()
        env.step(hold(env))
        t2 = arm._target_qpos.clone()
        moved[name] = (float((t1 - t0)[0, 0]), float((t2 - t1)[0, 0]))
    d = moved["sim"][0]
    assert d > 0.02 and moved["sim"][1] < 0.5 * d, moved  # no second move (the target is qpos + delta)
    assert abs(moved["proxy-real"][0]) < 1e-3, moved  # the first step holds
    assert moved["proxy-real"][1] == pytest.approx(d, rel=0.3), moved


def test_proxy_real_draws_a_robot_side_gap_each_episode_and_records_it():
    env = make("proxy-real")
    try:
        draws = []
        for seed in (0, 1):
            env.reset(seed=seed)
            u = env.unwrapped
            phys, robot = u.world_params["physics"], u.world_params["robot"]
            assert phys["latency_steps"][0] in (1, 2, 3) and 0.8 <= phys["pd_gain_scale"][0] <= 1.25
            assert len(robot["joint_friction"][0]) == 7 and all(0 <= f <= 0.3 for f in robot["joint_friction"][0])
            j = u.agent.robot.active_joints_map["joint_1"]._objs[0]
            assert j.friction == pytest.approx(robot["joint_friction"][0][0], rel=1e-4)
            draws.append(phys["pd_gain_scale"][0])
        assert draws[0] != draws[1]
    finally:
        env.close()
    off = make("proxy-real", robot_gap=False)
    try:
        off.reset(seed=0)
        assert off.unwrapped.world_params["physics"]["latency_steps"] == [0]
        assert off.unwrapped.world_params["robot_gap"]["encoder_noise"] == 0.0
    finally:
        off.close()


def test_sim_world_loads_given_packages(tmp_path):
    from roboseek_ms.reconstruct.objects import write_library

    pk = write_library(tmp_path, seed=5, categories=["drawer_cabinet", "banana"])
    env = make("sim", packages=dict(pk))
    try:
        env.reset(seed=0)
        u = env.unwrapped
        assert u.package_dirs["banana"] == pk["banana"]
        assert read_package(pk["drawer_cabinet"])["name"] == "drawer_cabinet_5"
        assert u.step_names == STEPS
    finally:
        env.close()
    # the sim world's domain randomisation (the method's): draws per episode, recorded, seeded
    dr = make("sim", packages=dict(pk), domain_randomization=True)
    try:
        draws = []
        for seed in (0, 1, 0):
            dr.reset(seed=seed)
            wp = dr.unwrapped.world_params
            assert wp["domain_randomization"] and wp["physics"]["latency_steps"][0] in (1, 2, 3)
            j = dr.unwrapped.agent.robot.active_joints_map["joint_1"]._objs[0]
            assert j.friction == pytest.approx(wp["robot"]["joint_friction"][0][0], rel=1e-4)
            draws.append(wp["physics"]["pd_gain_scale"][0])
        assert draws[0] != draws[1] and draws[0] == draws[2]
    finally:
        dr.close()
    with pytest.raises(ValueError, match="domain_randomization is the sim world's"):
        make("library", domain_randomization=True)
    with pytest.raises(KeyError, match=r"unknown package key.*'oven'.*drawer_cabinet"):
        make("sim", packages={"oven": tmp_path})
    with pytest.raises(ValueError, match=r"sim world is built from reconstructed packages.*\['banana'\]"):
        make("sim", packages={"drawer_cabinet": pk["drawer_cabinet"]})


def _ik_driver(env):
    from roboseek_ms.execute.reachers import IKReacher
    from roboseek_ms.execute.robot import robot_view

    u = env.unwrapped
    pol = IKReacher(robot_view(env).facts).policy  # the executor's IK: it keeps to the arm's branch

    def go(pos, quat, grip, n):
        pol.gripper = grip
        for _ in range(n):
            _, _, _, _, info = env.step(pol(u.agent.arm_qpos, pos, quat))
        return info

    return go


def test_scripted_grasp_and_pull_satisfy_the_first_steps(sim_env):
    """IK waypoints to the step keypoints (the executor's job, scripted): the handle grasp and
    the pull to the open_drawer target hold their predicates in physics."""
    env = sim_env
    u = env.unwrapped
    env.reset(seed=0)
    go = _ik_driver(env)
    hp, hq = step_keypoint_pose(env, "grasp_handle")
    approach = quat_to_matrix(hq)[..., :, 2]
    go(hp - 0.08 * approach, hq, 1.0, 80)
    for f in (0.75, 0.5, 0.25, 0.0):  # in along the approach axis, as the executor goes
        go(hp - 0.08 * f * approach, hq, 1.0, 15)
    info = go(hp, hq, -1.0, 15)
    assert bool(info["step_success/grasp_handle"][0]) and int(info["step_index"][0]) == 1
    op, oq = step_keypoint_pose(env, "open_drawer")
    info = go(op, oq, -1.0, 80)
    assert float(info["drawer_opening"][0]) > u.drawer_target - 0.01
    assert bool(info["step_success/open_drawer"][0]) and int(info["step_index"][0]) == 2


def test_scripted_pick_place_and_push_from_an_open_drawer(sim_env):
    """From the drawer open (teleported, step 2): pick the banana at its keypoint, release it
    above the drawer's inside, push the front shut at close_drawer's keypoint: overall success."""
    env = sim_env
    u = env.unwrapped
    env.reset(seed=0)
    u.set_drawer_opening(0.16)
    u.step_index[:] = 2
    go = _ik_driver(env)
    up = torch.tensor([0.0, 0.0, 1.0])
    bp, bq = step_keypoint_pose(env, "grasp_banana")
    go(bp + 0.15 * up, bq, 1.0, 60)
    go(bp, bq, 1.0, 25)
    go(bp, bq, -1.0, 10)
    info = go(bp + 0.2 * up, bq, -1.0, 30)
    assert bool(info["step_success/grasp_banana"][0]) and int(info["step_index"][0]) == 3
    assert float(u.banana.pose.p[0, 2]) > 0.1, "the banana is lifted"
    ap, aq = step_keypoint_pose(env, "place_banana")
    go(ap + 0.15 * up, aq, -1.0, 50)
    go(ap, aq, -1.0, 25)
    info = go(ap, aq, 1.0, 20)
    assert bool(info["banana_in_drawer"][0]) and bool(info["step_success/place_banana"][0])
    assert int(info["step_index"][0]) == 4 and not bool(info["success"][0])
    go(ap + 0.2 * up, aq, 1.0, 40)
    fp, fq = step_keypoint_pose(env, "close_drawer")
    axis = u._drawer_axis_world()
    front = fp + axis * u.drawer_opening[:, None]  # the face where it is now
    go(front + 0.06 * axis + 0.08 * up, fq, -1.0, 50)
    go(front + 0.04 * axis, fq, -1.0, 30)
    info = go(fp - 0.03 * axis, fq, -1.0, 60)  # a little past the closed front: the carcass stops it
    assert float(info["drawer_opening"][0]) < 0.01
    assert bool(info["banana_in_drawer"][0]) and bool(info["success"][0]) and int(info["step_index"][0]) == 5


def test_step_memo_reads_one_state_and_nothing_outside_step(sim_env):
    """Inside ``step`` keypoint poses and grasp checks are memoised (evaluate, the observation and
    the dense reward read the same state); after it a state set by hand is read anew."""
    env = sim_env
    u = env.unwrapped
    env.reset(seed=5)
    _, _, _, _, info = env.step(hold(env))
    assert u._memo is None, "the memo ends with the step"
    fresh = {s.name: s.success(u).bool() for s in u.task_steps}
    for name, v in fresh.items():
        assert torch.equal(info[f"step_success/{name}"], v), name
    before, _ = u.keypoint_pose("drawer_cabinet", "handle")
    u.set_drawer_opening(0.12)
    after, _ = u.keypoint_pose("drawer_cabinet", "handle")
    assert float(torch.linalg.norm(after - before)) > 0.11, "a teleported drawer is seen at once"
    # the step's info is that of the state after its physics: the same as asking afterwards
    _, _, _, _, info = env.step(hold(env))
    np.testing.assert_allclose(info["drawer_opening"].numpy(), u.drawer_opening.numpy(), atol=1e-7)
    # inside a step, a caller that changes what it got does not change what the others read
    u._memo = {}
    try:
        p_now, _ = u.keypoint_pose("drawer_cabinet", "handle")
        p_now += 1.0
        again, _ = u.keypoint_pose("drawer_cabinet", "handle")
        assert ("keypoint", "drawer_cabinet", "handle") in u._memo
    finally:
        u._memo = None
    np.testing.assert_allclose(again.numpy(), (p_now - 1.0).numpy(), atol=1e-6)
    u.set_drawer_opening(0.0)


def test_the_next_step_is_rolled_out_after_the_unrefined_and_the_refined_keypoint(sim_env):
    """CEM's check that a kept refinement leaves the next step no worse off runs that step for real:
    after the handle grasp, the nominal pull opens the drawer; after a grasp that closes 8 cm short
    of the handle (its 'refinement'), the same pull opens it less."""
    import copy

    from roboseek_ms.execute.reachers import load_reacher
    from roboseek_ms.execute.robot import robot_view
    from roboseek_ms.loop.refine_task import next_step_returns, nominal_source, sim_pointer

    u = sim_env.unwrapped
    source = nominal_source(sim_env, sim_pointer(sim_env, 0.0, 0.0, 0))
    refined = copy.deepcopy(source)
    refined.residuals["grasp_handle"] = [0.0, 0.0, -0.08]  # back along the grasp's approach
    reacher = load_reacher(robot_view(sim_env).facts, "ik")
    name, base, final = next_step_returns(sim_env, u.step_by_name("grasp_handle"), source, refined, reacher, [1])
    assert name == "open_drawer" and len(base) == len(final) == 1
    assert base[0] > 0.1, "the nominal grasp and pull open the drawer (its reward: the opening, m)"
    assert final[0] < base[0] - 0.05
    assert next_step_returns(sim_env, u.step_by_name("close_drawer"), source, refined, reacher, [1]) == (None, [], [])

"""RoboSeek-Reach-v1 in ManiSkill physics."""

import gymnasium as gym
import numpy as np
import pytest
import torch

import roboseek_ms  # noqa: F401
from roboseek_ms.agents import ROBOT_UIDS
from roboseek_ms.tasks.reach import DEFAULT_ATTENTION_SPACES


def make(uid, **kw):
    kw.setdefault("obs_mode", "state_dict")
    return gym.make("RoboSeek-Reach-v1", robot_uids=uid, **kw)


@pytest.mark.parametrize("uid", ROBOT_UIDS)
def test_reset_and_step_shapes(uid):
    env = make(uid)
    try:
        obs, info = env.reset(seed=0)
        n = len(env.unwrapped.agent.arm_joint_names)
        extra = obs["extra"]
        assert extra["joint_sin"].shape == (1, n) and extra["joint_cos"].shape == (1, n)
        assert torch.allclose(extra["joint_sin"] ** 2 + extra["joint_cos"] ** 2, torch.ones(1, n), atol=1e-5)
        assert extra["prev_action"].shape == (1, n + 1)
        assert extra["keypoint_pose"].shape == (1, 7) and extra["tcp_pose"].shape == (1, 7)
        assert env.action_space.shape == (n + 1,)
        action = env.action_space.sample()
        obs, reward, terminated, truncated, info = env.step(action)
        assert reward.shape == (1,) and terminated.shape == (1,) and truncated.shape == (1,)
        assert torch.allclose(obs["extra"]["prev_action"][0], torch.as_tensor(action), atol=1e-6)
        for term in ("dist", "dist_coarse", "dist_fine", "ori_err", "action_l2", "action_rate", "joint_vel"):
            assert info[f"reward/{term}"].shape == (1,), term
        assert float(info["reward/action_l2"]) == pytest.approx(float((torch.as_tensor(action) ** 2).sum()), rel=1e-5)
        flat = make(uid, obs_mode="state")
        try:
            o, _ = flat.reset(seed=0)
            assert o.ndim == 2 and o.shape[0] == 1
        finally:
            flat.close()
    finally:
        env.close()


@pytest.mark.parametrize("uid", ROBOT_UIDS)
def test_deterministic_under_a_seed(uid):
    def rollout(seed):
        env = make(uid)
        try:
            obs, _ = env.reset(seed=seed)
            out = [obs["extra"]["keypoint_pose"].clone()]
            rng = np.random.default_rng(0)
            for _ in range(5):
                a = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
                obs, r, *_ = env.step(a)
                out += [obs["extra"]["tcp_pose"].clone(), r.clone()]
            return out
        finally:
            env.close()

    a, b, c = rollout(3), rollout(3), rollout(4)
    assert all(torch.equal(x, y) for x, y in zip(a, b))
    assert not torch.allclose(a[0], c[0])


@pytest.mark.parametrize("uid", ROBOT_UIDS)
def test_keypoints_come_from_the_attention_space_given_to_make(uid):
    space = dict(center_pos=(0.3, 0.1, 0.15), half_extents=(0.02, 0.03, 0.01), cone_half_angle=0.1)
    env = make(uid, attention_space=space)
    try:
        u = env.unwrapped
        for seed in range(5):
            obs, _ = env.reset(seed=seed)
            kp = obs["extra"]["keypoint_pose"]
            assert bool(u.attention_space.contains(kp[:, :3], kp[:, 3:]).all()), kp
            assert float((kp[0, :3] - torch.tensor([0.3, 0.1, 0.15])).abs().max()) <= 0.03 + 1e-5
    finally:
        env.close()


def test_reset_option_sets_the_keypoint_and_success_follows_the_tolerances():
    env = make("kinova_gen3", robot_init_qpos_noise=0.0)
    try:
        u = env.unwrapped
        obs, _ = env.reset(seed=0)
        tcp = obs["extra"]["tcp_pose"]
        # keypoint exactly at the TCP: success at once
        obs, _ = env.reset(seed=0, options=dict(keypoint_pos=tcp[:, :3], keypoint_quat=tcp[:, 3:]))
        zero = torch.zeros(1, env.action_space.shape[0])
        _, _, terminated, _, info = env.step(zero)
        assert bool(info["success"]) and bool(terminated)
        # 2 cm away along x: no success with 1 cm, success with 3 cm
        off = tcp[:, :3] + torch.tensor([[0.02, 0, 0]])
        env.reset(seed=0, options=dict(keypoint_pos=off, keypoint_quat=tcp[:, 3:]))
        _, _, _, _, info = env.step(zero)
        assert not bool(info["success"])
        assert float(info["position_error"]) == pytest.approx(0.02, abs=2e-3)
        u.success_pos_tol = 0.03
        _, _, _, _, info = env.step(zero)
        assert bool(info["success"])
    finally:
        env.close()


@pytest.mark.parametrize("uid", ROBOT_UIDS)
def test_default_attention_space_is_reachable(uid):
    """IK (three starts) reaches 99.5 % of 1000 default keypoints within the success tolerances
    (1 cm / 0.1 rad), and 97 % to 1 mm / 0.01 rad: the actuator is judged on keypoints that a
    joint configuration can reach."""
    from roboseek_ms.agents import KinovaGen3, Piper
    from roboseek_ms.agents.kinematics import homogeneous, solve_ik
    from roboseek_ms.agents.model import robot_model
    from roboseek_ms.utils.geometry import quat_to_matrix

    model = robot_model(uid)
    n = 1000
    pos, quat = DEFAULT_ATTENTION_SPACES[uid].sample(n, torch.Generator().manual_seed(7))
    goal = homogeneous(quat_to_matrix(quat.double()), pos.double())
    rest = torch.tensor({"kinova_gen3": KinovaGen3, "piper": Piper}[uid].keyframes["rest"].qpos[: model.chain.dof])
    g = torch.Generator().manual_seed(0)
    ok = torch.zeros(n, dtype=torch.bool)
    within = torch.zeros(n, dtype=torch.bool)
    for k in range(3):
        q0 = rest.double() + (0.4 * k) * torch.randn(model.chain.dof, generator=g, dtype=torch.float64)
        q0 = torch.minimum(torch.maximum(q0, model.lower), model.upper)
        _, pe, re = solve_ik(model.chain, goal, q0.expand(n, -1), model.lower, model.upper, iters=100)
        ok |= (pe < 1e-3) & (re < 1e-2)
        within |= (pe < 0.01) & (re < 0.1)
    assert float(within.float().mean()) >= 0.995, float(within.float().mean())
    assert float(ok.float().mean()) >= 0.97, float(ok.float().mean())


@pytest.mark.parametrize("uid", ROBOT_UIDS)
def test_closed_form_kinematics_match_the_link_by_link_pass(uid):
    """The revolute fast path (fixed joints folded, closed-form Jacobian) against the link-by-link
    pass and central differences, with a tip offset; a chain with a prismatic joint takes the
    general path."""
    from roboseek_ms.agents.facts import JointFact
    from roboseek_ms.agents.kinematics import KinematicChain, homogeneous
    from roboseek_ms.agents.model import robot_model
    from roboseek_ms.utils.geometry import quat_to_matrix

    model = robot_model(uid)
    chain = model.chain
    assert chain._revolute_only
    g = torch.Generator().manual_seed(3)
    q = model.lower + (model.upper - model.lower) * torch.rand(32, chain.dof, generator=g, dtype=torch.float64)
    links = chain.forward(q, all_links=True)
    torch.testing.assert_close(chain.forward(q), links[chain.tip], atol=1e-12, rtol=0)
    quat = torch.nn.functional.normalize(torch.randn(1, 4, generator=g, dtype=torch.float64), dim=-1)
    off = homogeneous(quat_to_matrix(quat)[0], torch.tensor([0.02, -0.01, 0.06], dtype=torch.float64))
    t, jac = chain.forward_jacobian(q, off)
    torch.testing.assert_close(t, links[chain.tip] @ off, atol=1e-12, rtol=0)
    assert jac.shape == (32, 6, chain.dof)
    torch.testing.assert_close(jac, chain.jacobian_numeric(q, off), atol=1e-7, rtol=0)
    # a different configuration gives a different Jacobian (the check above can fail)
    assert float((chain.jacobian(q.flip(0)) - chain.jacobian(q)).abs().max()) > 0.01

    slide = [JointFact("a", "revolute", "base", "l1", (0, 0, 0.1), (0, 0, 0), (0, 0, 1), -3, 3, 1, 1),
             JointFact("b", "prismatic", "l1", "l2", (0.2, 0, 0), (0.3, 0, 0), (1, 0, 0), 0, 1, 1, 1),
             JointFact("c", "revolute", "l2", "tip", (0, 0, 0.05), (0, 0, 0), (0, 1, 0), -3, 3, 1, 1)]
    mixed = KinematicChain(slide, "tip")
    assert not mixed._revolute_only
    qm = torch.tensor([[0.3, 0.2, -0.4], [1.0, 0.5, 0.7]], dtype=torch.float64)
    tm, jm = mixed.forward_jacobian(qm)
    torch.testing.assert_close(tm, mixed.forward(qm, all_links=True)["tip"], atol=1e-12, rtol=0)
    # the slide's column: its axis in the world (the frame it slides in), no turn
    slide_axis = mixed.forward(qm, all_links=True)["l2"][:, :3, 0]
    torch.testing.assert_close(jm[:, :3, 1], slide_axis, atol=1e-6, rtol=0)
    torch.testing.assert_close(jm[:, 3:, 1], torch.zeros(2, 3, dtype=torch.float64), atol=1e-6, rtol=0)


@pytest.mark.parametrize("uid", ROBOT_UIDS)
def test_scripted_ik_reacher_succeeds_in_physics(uid):
    """Agents, controllers, task and success predicate together: IK + joint steps reach."""
    from roboseek_ms.execute.scripted import IKReachPolicy

    env = make(uid)
    try:
        u = env.unwrapped
        wins = 0
        for seed in range(4):
            obs, _ = env.reset(seed=seed)
            policy = IKReachPolicy(uid, u.agent.arm_delta_limit)
            for _ in range(80):
                kp = obs["extra"]["keypoint_pose"]
                obs, reward, terminated, truncated, info = env.step(policy(u.agent.arm_qpos, kp[:, :3], kp[:, 3:]))
                if bool(terminated):
                    break
            if float(policy.ik_position_error) < 1e-3:
                wins += int(bool(info["success"]))
                assert float(info["reward/dist"]) <= 0.01
        assert wins >= 3, wins
    finally:
        env.close()


def _dynamics(env):
    agent = env.unwrapped.agent
    joints = [agent.robot.active_joints_map[n]._objs[0] for n in agent.arm_joint_names]
    masses = {lk.name: lk._objs[0].mass for lk in agent.robot.links}
    return (np.array([j.stiffness for j in joints]), np.array([j.damping for j in joints]),
            np.array([j.friction for j in joints]), masses)


def test_domain_randomization_draws_dynamics_within_range_every_episode():
    """PD gains, joint friction and link masses are drawn per episode (CPU simulator) inside the
    configured ranges around the agent's nominal values; without randomisation they stay nominal."""
    from roboseek_ms.tasks.reach import ReachRandomization

    r = ReachRandomization()
    plain, rand = make("piper"), make("piper", domain_randomization=True)
    try:
        plain.reset(seed=0)
        k0, d0, f0, m0 = _dynamics(plain)
        agent = plain.unwrapped.agent
        assert np.allclose(k0, agent.arm_stiffness) and np.allclose(d0, agent.arm_damping)
        draws = []
        for seed in (1, 2):
            rand.reset(seed=seed)
            draws.append(_dynamics(rand))
        for k, d, f, m in draws:
            assert np.all(k >= k0 * r.stiffness_scale[0] - 1e-3) and np.all(k <= k0 * r.stiffness_scale[1] + 1e-3)
            assert np.all(d >= d0 * r.damping_scale[0] - 1e-3) and np.all(d <= d0 * r.damping_scale[1] + 1e-3)
            assert np.all(f >= r.joint_friction[0]) and np.all(f <= r.joint_friction[1] + 1e-6)
            scaled = [m[name] / m0[name] for name in m0 if m0[name] > 0]
            assert min(scaled) >= r.mass_scale[0] - 1e-4 and max(scaled) <= r.mass_scale[1] + 1e-4
            assert not np.allclose(k, k0) and not np.allclose(scaled, 1.0)
        assert not np.allclose(draws[0][0], draws[1][0]), "the gains must be drawn anew each episode"
        plain.reset(seed=3)
        assert np.allclose(_dynamics(plain)[0], k0)
    finally:
        plain.close()
        rand.close()

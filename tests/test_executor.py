"""The long-horizon executor: waypoints and gripper logic per mode, safe transitions, a whole
scripted run of Drawer Placing, rollout snapshots, and CEM on one step in physics."""

from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import torch

import roboseek_ms  # noqa: F401
from roboseek_ms.execute import executor as ex
from roboseek_ms.tasks.drawer_placing import ENV_ID
from roboseek_ms.tasks.steps import TaskStep, step_keypoint_pose
from roboseek_ms.utils.geometry import quat_angle, quat_to_matrix

DOWN = torch.tensor([[0.0, 1.0, 0.0, 0.0]])


def _step(gripper, motion=None):
    return TaskStep("s", "banana", "grasp", gripper, reward=lambda e: torch.zeros(1),
                    success=lambda e: torch.zeros(1, dtype=torch.bool), motion=motion)


def _fake_env(p=(0.4, 0.0, 0.2), q=(0.0, 1.0, 0.0, 0.0)):
    pose = SimpleNamespace(p=torch.tensor([p]), q=torch.tensor([q]))
    return SimpleNamespace(agent=SimpleNamespace(tcp_pose=pose))


def test_default_motions_follow_the_gripper_modes():
    pos = torch.tensor([[0.5, 0.1, 0.05]])
    w = ex.step_motion(None, _step("open_then_close"), pos, DOWN)
    assert [x.gripper for x in w] == [ex.OPEN] * (ex.APPROACH_PIECES + 1) + [ex.CLOSED]
    # the back-off point lies before the keypoint along the approach axis (down: above it) ...
    np.testing.assert_allclose(w[0].pos[0].numpy(), [0.5, 0.1, 0.05 + ex.APPROACH_BACKOFF], atol=1e-6)
    # ... and the way in from it follows that axis, in equal pieces, to the keypoint
    line = torch.stack([x.pos[0] for x in w[:-1]])
    np.testing.assert_allclose(line[:, :2].numpy(), np.tile([[0.5, 0.1]], (len(line), 1)), atol=1e-6)
    np.testing.assert_allclose(np.diff(line[:, 2].numpy()), -ex.APPROACH_BACKOFF / ex.APPROACH_PIECES, atol=1e-6)
    assert torch.equal(w[-2].pos, pos) and w[-1].hold > 0 and all(x.hold == 0 for x in w[:-1])
    assert not any(x.via for x in w), "the approach is not to be cut short"
    w = ex.step_motion(None, _step("release"), pos, DOWN)
    assert [x.gripper for x in w] == [ex.CLOSED, ex.CLOSED, ex.OPEN]
    assert float(w[0].pos[0, 2]) == pytest.approx(0.05 + ex.RELEASE_HEIGHT) and w[2].hold > 0
    w = ex.step_motion(None, _step("closed"), pos, DOWN)
    assert all(x.gripper == ex.CLOSED for x in w) and torch.equal(w[0].pos, pos)
    custom = [ex.Waypoint(pos, DOWN, ex.CLOSED)]
    assert ex.step_motion(None, _step("closed", motion=lambda e, p, q: custom), pos, DOWN) == custom


def test_transitions_let_go_before_a_new_grasp_and_lift_before_carrying():
    horizontal = torch.tensor([[0.5, 0.5, 0.5, 0.5]])  # approach axis along +x
    env = _fake_env((0.46, 0.0, 0.09), horizontal[0].tolist())
    assert ex.transition(env, None, _step("open_then_close")) == []
    w = ex.transition(env, _step("closed"), _step("open_then_close"), None, DOWN)
    assert w[0].gripper == ex.OPEN and w[0].hold > 0, "opens where it is first"
    assert all(x.gripper == ex.OPEN for x in w)
    axis = quat_to_matrix(horizontal)[0, :, 2]
    assert float((w[1].pos[0] - torch.tensor([0.46, 0.0, 0.09])) @ axis) == pytest.approx(-ex.BACK_OFF, abs=1e-6)
    # a side grasp: straight up first, holding the orientation ...
    rise = [x for x in w[2:] if not x.relative]
    assert len(rise) == 4 and all(x.via and torch.allclose(x.quat, horizontal) for x in rise)
    np.testing.assert_allclose(np.diff([float(x.pos[0, 2]) for x in w[1:2] + rise]), ex.SIDE_RISE / 4, atol=1e-6)
    # ... then the turn in place (offsets of zero from where the rise got to), then the rest of the rise
    turn = [x for x in w if x.relative]
    assert len(turn) == ex.TURN_PIECES + 1 and all(float(x.pos.abs().max()) == 0 for x in turn[:-1])
    angles = [float(quat_angle(x.quat[0], horizontal[0])) for x in turn[:-1]]
    assert all(b > a for a, b in zip(angles, angles[1:])), "the turn goes in steps, one way"
    assert torch.allclose(turn[-2].quat, DOWN, atol=1e-6), "turned to the next grasp's orientation when risen"
    np.testing.assert_allclose(turn[-1].pos[0].numpy(), [0, 0, ex.RISE - ex.SIDE_RISE], atol=1e-6)
    # a top grasp lets go, backs off up and rises turning on the way (no turn in place)
    env = _fake_env((0.5, -0.3, 0.02))
    w = ex.transition(env, _step("closed"), _step("open_then_close"), None, DOWN)
    assert not any(x.relative for x in w)
    assert float(w[-1].pos[0, 2]) == pytest.approx(0.02 + ex.BACK_OFF + ex.RISE, abs=1e-6)
    # carrying: straight up to the travel height over the release point, fingers closed
    env = _fake_env((0.5, -0.3, 0.02))
    w = ex.transition(env, _step("open_then_close"), _step("release"), torch.tensor([[0.7, 0.0, 0.16]]), DOWN)
    assert all(x.gripper == ex.CLOSED for x in w)
    np.testing.assert_allclose(w[-1].pos[0].numpy(), [0.5, -0.3, 0.16 + ex.RELEASE_HEIGHT], atol=1e-6)
    # after a release: back away (up for a top grasp), and close the fingers before a push
    env = _fake_env((0.7, 0.0, 0.16))
    w = ex.transition(env, _step("release"), _step("closed"))
    assert w[0].gripper == ex.OPEN and float(w[0].pos[0, 2]) == pytest.approx(0.16 + ex.BACK_OFF)
    assert w[-1].gripper == ex.CLOSED and w[-1].hold > 0


def test_free_space_moves_go_level_then_down_and_stay_in_short_pieces():
    p, q = torch.tensor([[0.5, 0.0, 0.25]]), DOWN
    to = ex.Waypoint(torch.tensor([[0.5, -0.33, 0.08]]), DOWN, ex.OPEN)
    w = ex.free_space_path(p, q, to)
    pts = torch.cat([p, *[x.pos for x in w], to.pos])
    corner = int(torch.nonzero(torch.isclose(pts[:, 1], torch.tensor(-0.33)))[0])
    assert torch.allclose(pts[: corner + 1, 2], torch.tensor(0.25)), "level at the TCP's height first"
    assert torch.allclose(pts[corner:, :2], torch.tensor([0.5, -0.33])), "then straight down"
    assert float(torch.linalg.norm(pts.diff(dim=0), dim=-1).max()) <= ex.FREE_SPACE_PIECE + 1e-6
    assert not torch.equal(w[-1].pos, to.pos), "the target itself is the motion's own waypoint"
    # rising (or level): one straight line; a short move: nothing
    w = ex.free_space_path(torch.tensor([[0.5, -0.33, 0.08]]), q, ex.Waypoint(torch.tensor([[0.6, 0.0, 0.25]]), DOWN, ex.OPEN))
    d = torch.cat([x.pos for x in w]) - torch.tensor([0.5, -0.33, 0.08])
    direction = torch.tensor([0.1, 0.33, 0.17]) / torch.linalg.norm(torch.tensor([0.1, 0.33, 0.17]))
    assert torch.allclose(d / torch.linalg.norm(d, dim=-1, keepdim=True), direction.expand_as(d), atol=1e-5)
    assert ex.free_space_path(p, q, ex.Waypoint(p + 0.03, DOWN, ex.OPEN)) == []


@pytest.fixture(scope="module")
def env():
    e = gym.make(ENV_ID, robot_uids="kinova_gen3", obs_mode="state_dict", sim_backend="physx_cpu")
    yield e
    e.close()


class GripperLog(gym.Wrapper):
    """Records the gripper command and TCP-to-keypoint distance of every control step."""

    def __init__(self, env, step):
        super().__init__(env)
        self.task_step, self.log = step, []

    def step(self, action):
        out = self.env.step(action)
        p, _ = step_keypoint_pose(self.env, self.task_step)
        d = float(torch.linalg.norm(self.env.unwrapped.agent.tcp_pose.p - p))
        self.log.append((float(torch.as_tensor(action).reshape(-1)[-1]), d))
        return out


def test_grasp_step_keeps_the_gripper_open_until_the_keypoint_then_closes(env):
    u = env.unwrapped
    env.reset(seed=0)
    step = u.step_by_name("grasp_handle")
    logged = GripperLog(env, step)
    pos, quat = ex.KeypointSource()(u, step)
    out = ex.run_step(logged, step, pos, quat, ex.IKReacher(env))
    grip = np.array([g for g, _ in logged.log])
    dist = np.array([d for _, d in logged.log])
    first_close = int(np.argmax(grip < 0))
    assert grip[0] == ex.OPEN and (grip[:first_close] == ex.OPEN).all() and (grip[first_close:] == ex.CLOSED).all()
    assert dist[first_close - 1] <= 0.006 + 1e-4, "closes only once the keypoint is reached"
    assert dist[:first_close].min() > 0 and out.success == [True] and out.steps[0] <= step.budget
    assert dist.min() - 1e-4 <= out.reach_gap[0] < 0.006, (out.reach_gap, dist.min())


def test_a_keypoint_behind_the_handle_leaves_a_reach_gap(env):
    """3 cm past the handle along the approach axis the hand is stopped by the handle: the step's
    reach gap (CEM's objective counts it) is most of those 3 cm (measured: 19.6 mm)."""
    u = env.unwrapped
    env.reset(seed=0)
    step = u.step_by_name("grasp_handle")
    pos, quat = ex.KeypointSource()(u, step)
    deep = pos + 0.03 * ex.approach_axis(quat)
    out = ex.run_step(env, step, deep, quat, ex.IKReacher(env))
    assert out.reach_gap[0] > 0.015, out.reach_gap


def test_a_keypoint_off_the_handle_along_the_closing_axis_leaves_a_reach_gap(env):
    """2 cm off along the fingers' closing axis the grasp still holds and the task reward is
    about the handle's own, but the closing fingers shove the hand onto the handle: the reach gap,
    measured where the hand ends, shows it (measured: 15 mm)."""
    from roboseek_ms.utils.geometry import quat_to_matrix

    u = env.unwrapped
    env.reset(seed=0)
    step = u.step_by_name("grasp_handle")
    pos, quat = ex.KeypointSource()(u, step)
    out = ex.run_step(env, step, pos + 0.02 * quat_to_matrix(quat)[..., :, 1], quat, ex.IKReacher(env))
    assert out.success == [True] and out.reward[0] > 0.49
    assert out.reach_gap[0] > 0.01, out.reach_gap


def test_executor_runs_drawer_placing_to_success(env):
    """The executor with the IK reacher and the task's own keypoints, from the reset state."""
    env.reset(seed=0)
    r = ex.execute_task(env, reacher=ex.IKReacher(env))
    assert r["success"] == [True], r["step_success"]
    assert all(v == [True] for v in r["step_success"].values())
    assert [o.name for o in r["steps"]] == env.unwrapped.step_names
    assert r["elapsed_steps"] < 600


def test_keypoint_source_applies_residuals_in_the_keypoint_frame(env):
    u = env.unwrapped
    env.reset(seed=1)
    step = u.step_by_name("grasp_handle")
    p0, q0 = ex.KeypointSource()(u, step)
    p1, q1 = ex.KeypointSource(residuals={"grasp_handle": [0.0, 0.0, 0.02]})(u, step)
    axis = quat_to_matrix(q0)[0, :, 2]  # the residual's z is the approach axis
    np.testing.assert_allclose((p1 - p0)[0].numpy(), (0.02 * axis).numpy(), atol=1e-6)
    g = torch.Generator().manual_seed(0)
    pn = torch.stack([ex.KeypointSource(noise_std=0.01, generator=g)(u, step)[0][0] for _ in range(200)])
    assert 0.007 < float((pn - p0[0]).std(0).mean()) < 0.013


def test_snapshot_restores_the_start_of_a_step(env):
    from roboseek_ms.cem.step import EnvSnapshot, run_to_step

    u = env.unwrapped
    reacher = ex.IKReacher(env)
    run_to_step(env, "open_drawer", 0, reacher)
    assert int(u.step_index[0]) == 1
    snap = EnvSnapshot(env)
    step = u.step_by_name("open_drawer")
    prev = u.step_by_name("grasp_handle")
    results = []
    for _ in range(2):
        snap.restore(env)
        assert int(u.step_index[0]) == 1 and bool(u._handle_grasped()[0])
        pos, quat = ex.KeypointSource()(u, step)
        out = ex.run_step(env, step, pos, quat, reacher, prev)
        results.append((out.reward[0], out.steps[0], float(u.drawer_opening[0])))
    assert results[0][2] > 0.13 and results[0][0] == pytest.approx(results[1][0], abs=2e-3)
    assert results[0][1] == results[1][1]


@pytest.mark.slow
def test_cem_on_a_physics_step_moves_a_noisy_prior_onto_the_keypoint(env):
    """grasp_handle with a 3 cm prior, at 48 rollouts (m=8, k=2, T=6; smaller budgets are a coin
    toss, see bench/cem_budget.py): the refined keypoint is much nearer the handle (a few
    minutes on 2 cores). With the task reward alone (reach_gap_weight=0) this seed ended at 23 mm
    from a 29 mm prior; the reach gap in the objective fixed that."""
    from roboseek_ms.cem.optimizer import CEMConfig
    from roboseek_ms.cem.step import step_cem

    cfg = CEMConfig(m=8, n=1, k=2, max_iters=6, eps=1e-7, noise_std=0.01, seed=3)
    rep = step_cem(env, "grasp_handle", 0.03, seed=3, cfg=cfg, reacher=ex.IKReacher(env), progress=False)
    assert rep["keypoint_error_prior_m"] > 0.02
    assert rep["keypoint_error_final_m"] < 0.6 * rep["keypoint_error_prior_m"]
    assert rep["reward_final"] > rep["reward_prior"]
    assert rep["rollouts"] == 8 * rep["iterations"] + 3  # + the prior's mean, CEM's and the keypoint
    assert rep["reward_keypoint"] > rep["reward_prior"] and rep["success_keypoint"] == 1.0
    assert len(rep["_result"].history) == rep["iterations"]


def test_a_banana_shoved_into_the_hand_leaves_a_reach_gap(env):
    """2 cm off the banana along the closing axis the hand gets there and the grasp holds with
    about the banana's own reward, but the closing fingers shove the banana 2 cm into the hand:
    the reach gap counts how far the object's keypoint moved (measured: 19.6 mm; at the
    keypoint itself 2.3 mm)."""
    from roboseek_ms.cem.step import load_reacher, prepare_step_start

    u = env.unwrapped
    reacher = load_reacher(env, "ik", "kinova_gen3")
    start = prepare_step_start(env, "grasp_banana", 100, reacher)
    pos, quat = ex.KeypointSource()(u, start.step)
    outs = {}
    for name, off in (("at", 0.0), ("off", 0.02)):
        start.snapshot.restore(env)
        outs[name] = ex.run_step(env, start.step, pos + off * quat_to_matrix(quat)[..., :, 1], quat, reacher,
                                 start.previous)
    assert outs["at"].success == [True] and outs["at"].reach_gap[0] < 0.005, outs["at"].reach_gap
    assert outs["off"].success == [True] and outs["off"].reward[0] > outs["at"].reward[0] - 0.002
    assert outs["off"].reach_gap[0] > 0.015, outs["off"].reach_gap


def test_rollout_workers_give_the_same_returns_as_one_process(env):
    """Two CEM iterations on grasp_handle, once all in this process and once shared with a worker
    process: the same candidates, and returns and final mean within what restoring a snapshot
    reproduces (PhysX keeps solver caches outside the state dict: a rollout depends slightly on
    the one before it in its env; measured 3e-5 in a return); a worker whose state differs from
    this process's after taking its snapshot is an error naming the step."""
    from roboseek_ms.cem.optimizer import CEMConfig
    from roboseek_ms.cem.pool import EnvSpec, RolloutPool, state_fingerprint
    from roboseek_ms.cem.step import prepare_step_start, step_cem

    cfg = CEMConfig(m=3, n=2, k=1, max_iters=2, eps=1e-7, noise_std=0.01, seed=5)
    reacher = ex.IKReacher(env)
    alone = step_cem(env, "grasp_handle", 0.03, seed=5, cfg=cfg, reacher=reacher, progress=False)
    with RolloutPool(EnvSpec(ENV_ID, "kinova_gen3"), workers=1) as pool:
        shared = step_cem(env, "grasp_handle", 0.03, seed=5, cfg=cfg, reacher=reacher, progress=False, pool=pool)
        assert pool.workers == 1
        # the start of a later step: the worker takes this process's snapshot (re-running the
        # grasp had let two processes drift apart) and must then hold the same state
        start = prepare_step_start(env, "place_banana", 5, reacher)
        mine = state_fingerprint(env)
        pool.prepare("place_banana", 5, start.snapshot, start.keypoint_quat, mine)
        with pytest.raises(RuntimeError, match="another start state for step 'place_banana'"):
            pool.prepare("place_banana", 5, start.snapshot, start.keypoint_quat, mine + 0.01)
    for a, b in zip(alone["_result"].history, shared["_result"].history):
        np.testing.assert_allclose(a["candidates"], b["candidates"], atol=1e-5)
        np.testing.assert_allclose(a["returns"], b["returns"], atol=2e-3)
    assert alone["mean_final"] == pytest.approx(shared["mean_final"], abs=1e-5)
    assert alone["reward_final"] == pytest.approx(shared["reward_final"], abs=2e-3)
    assert shared["rollouts"] == alone["rollouts"] == 3 * 2 * 2 + 3 * 2


def test_finetuning_around_a_prior_writes_a_loadable_actuator(tmp_path):
    """A short DAgger run on the twin over the prior's box: the checkpoint loads and the auto
    reacher then counts that box as the actuator's."""
    from roboseek_ms.policy.checkpoint import load_actuator
    from roboseek_ms.rl.finetune import finetune_actuator, prior_space

    space = prior_space((0.5, -0.3, 0.05), (0.0, 1.0, 0.0, 0.0), prior_noise=0.03)
    assert space.half_extents == (0.06, 0.06, 0.06)
    rep = finetune_actuator("kinova_gen3", space, steps=2048, out=tmp_path / "ft.pt", num_envs=64, progress=False)
    policy, meta = load_actuator(rep["checkpoint"])
    assert meta["finetune_space"]["center_pos"] == [0.5, -0.3, 0.05] and rep["iterations"] >= 1
    assert 0.0 <= rep["twin_success_after"] <= 1.0
    act = ex.ActuatorReacher(None, policy, [space])
    inside = act.covers(torch.tensor([[0.52, -0.28, 0.06]]), DOWN)
    outside = act.covers(torch.tensor([[0.3, 0.2, 0.3]]), DOWN)
    assert inside.tolist() == [True] and outside.tolist() == [False]
    with pytest.raises(ValueError, match="steps > 0"):
        finetune_actuator("kinova_gen3", space, steps=0)

"""The long-horizon executor: waypoints and gripper logic per mode, safe transitions, the boundary
(the robot's view and nothing else), a whole run of Drawer Placing from perception, step starts."""

from dataclasses import replace

import numpy as np
import pytest
import torch

import roboseek_ms  # noqa: F401
from roboseek_ms.execute.robot import BoundaryError, robot_view
from roboseek_ms.tasks import motion as ex
from roboseek_ms.tasks.steps import TaskStep, step_keypoint_pose
from roboseek_ms.utils.geometry import quat_angle, quat_to_matrix

DOWN = torch.tensor([[0.0, 1.0, 0.0, 0.0]])


def _step(gripper, motion=None):
    return TaskStep("s", "banana", "grasp", gripper, reward=lambda e: torch.zeros(1),
                    success=lambda e: torch.zeros(1, dtype=torch.bool), motion=motion)


def _fake_env(p=(0.4, 0.0, 0.2), q=(0.0, 1.0, 0.0, 0.0)):
    return torch.tensor([p]), torch.tensor([q])


def test_default_motions_follow_the_gripper_modes():
    pos = torch.tensor([[0.5, 0.1, 0.05]])
    w = ex.step_motion(_step("open_then_close"), pos, DOWN)
    assert [x.gripper for x in w] == [ex.OPEN] * (ex.APPROACH_PIECES + 1) + [ex.CLOSED]
    # the back-off point lies before the keypoint along the approach axis (down: above it) ...
    np.testing.assert_allclose(w[0].pos[0].numpy(), [0.5, 0.1, 0.05 + ex.APPROACH_BACKOFF], atol=1e-6)
    # ... and the way in from it follows that axis, in equal pieces, to the keypoint
    line = torch.stack([x.pos[0] for x in w[:-1]])
    np.testing.assert_allclose(line[:, :2].numpy(), np.tile([[0.5, 0.1]], (len(line), 1)), atol=1e-6)
    np.testing.assert_allclose(np.diff(line[:, 2].numpy()), -ex.APPROACH_BACKOFF / ex.APPROACH_PIECES, atol=1e-6)
    assert torch.equal(w[-2].pos, pos) and w[-1].hold > 0 and all(x.hold == 0 for x in w[:-1])
    assert not any(x.via for x in w), "the approach is not to be cut short"
    w = ex.step_motion(_step("release"), pos, DOWN)
    assert [x.gripper for x in w] == [ex.CLOSED, ex.CLOSED, ex.OPEN]
    assert float(w[0].pos[0, 2]) == pytest.approx(0.05 + ex.RELEASE_HEIGHT) and w[2].hold > 0
    w = ex.step_motion(_step("closed"), pos, DOWN)
    assert all(x.gripper == ex.CLOSED for x in w) and torch.equal(w[0].pos, pos)
    custom = [ex.Waypoint(pos, DOWN, ex.CLOSED)]
    assert ex.step_motion(_step("closed", motion=lambda p, q, m: custom), pos, DOWN) == custom


def test_transitions_let_go_before_a_new_grasp_and_lift_before_carrying():
    horizontal = torch.tensor([[0.5, 0.5, 0.5, 0.5]])  # approach axis along +x
    env = _fake_env((0.46, 0.0, 0.09), horizontal[0].tolist())
    assert ex.transition(None, _step("open_then_close"), *env) == []
    w = ex.transition(_step("closed"), _step("open_then_close"), *env, None, DOWN)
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
    w = ex.transition(_step("closed"), _step("open_then_close"), *env, None, DOWN)
    assert not any(x.relative for x in w)
    assert float(w[-1].pos[0, 2]) == pytest.approx(0.02 + ex.BACK_OFF + ex.RISE, abs=1e-6)
    # carrying: straight up to the travel height over the release point, fingers closed
    env = _fake_env((0.5, -0.3, 0.02))
    w = ex.transition(_step("open_then_close"), _step("release"), *env, torch.tensor([[0.7, 0.0, 0.16]]), DOWN)
    assert all(x.gripper == ex.CLOSED for x in w)
    np.testing.assert_allclose(w[-1].pos[0].numpy(), [0.5, -0.3, 0.16 + ex.RELEASE_HEIGHT], atol=1e-6)
    # after a release: back away (up for a top grasp), and close the fingers before a push
    env = _fake_env((0.7, 0.0, 0.16))
    w = ex.transition(_step("release"), _step("closed"), *env)
    assert w[0].gripper == ex.OPEN and float(w[0].pos[0, 2]) == pytest.approx(0.16 + ex.BACK_OFF)
    # ... then, a top-down release, up to RISE above it (clear of the drawer's front) before moving on
    assert [float(x.pos[0, 2]) for x in w[1:]] == pytest.approx([0.16 + ex.RISE] * 2, abs=1e-6)
    assert all(torch.allclose(x.pos[0, :2], torch.tensor([0.7, 0.0])) for x in w)
    assert w[-1].gripper == ex.CLOSED and w[-1].hold > 0
    # a side release backs off along its approach only (rising there would hit what is above)
    env = _fake_env((0.46, 0.0, 0.09), horizontal[0].tolist())
    w = ex.transition(_step("release"), _step("closed"), *env)
    assert len(w) == 2 and float(w[-1].pos[0, 2]) == pytest.approx(0.09, abs=1e-6)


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


ENV_ID = "RoboSeek-DrawerPlacing-v1"


@pytest.fixture(scope="module")
def env():
    from roboseek_ms.tasks.registry import make_task_env

    e = make_task_env(ENV_ID, "kinova_gen3", "proxy-real")
    yield e
    e.close()


def _oracle(env, pixel_noise=4.0, wrong=0.0, seed=0):
    from roboseek_ms.execute.robot import true_camera
    from roboseek_ms.perception.pointing import OraclePointer

    u = env.unwrapped
    return OraclePointer(lambda st, e: step_keypoint_pose(u, st)[0][e].cpu().numpy(), lambda: true_camera(env),
                         pixel_noise, wrong, seed=seed)


@pytest.mark.parametrize("name", ["unwrapped", "env", "scene", "agent", "objects", "keypoint_pose", "task_steps",
                                  "evaluate", "get_state_dict", "step_index", "drawer_opening", "_env", "__dict__"])
def test_the_robot_view_has_no_path_to_the_env(env, name):
    robot = robot_view(env, seed=0)
    with pytest.raises(BoundaryError, match=repr(name)):
        getattr(robot, name)


def test_the_robot_view_cannot_be_changed_or_pickled_and_hides_its_closures(env):
    import pickle

    robot = robot_view(env, seed=0)
    with pytest.raises(BoundaryError, match="read-only"):
        robot.facts = None
    with pytest.raises(BoundaryError, match="pickled"):
        pickle.dumps(robot)
    assert not hasattr(robot, "__dict__")
    public = [n for n in dir(robot) if not n.startswith("_")]
    assert sorted(public) == ["camera", "command", "facts", "gripper_opening", "joint_positions", "link_positions",
                              "num_envs", "tcp_pose", "time"]


def test_proprioception_is_noisy_and_the_tcp_comes_from_the_robots_own_fk(env):
    env.reset(seed=3)
    u = env.unwrapped
    robot = robot_view(env, seed=3)
    q = robot.joint_positions()
    noise = (q - u.agent.arm_qpos.cpu()).abs().max()
    assert 1e-6 < float(noise) < 5 * u.robot_gap.encoder_noise
    p, _ = robot.tcp_pose()
    assert float(torch.linalg.norm(p - u.agent.tcp_pose.p.cpu())) < 0.005  # FK on noisy joints, near the truth
    views = robot.camera()
    assert len(views) == 1 and views[0].depth.shape == (240, 320)
    holes = float((views[0].depth == 0).mean())
    assert 0.005 < holes < 0.2, holes
    true_T = u.task_camera_images()["cam2world_gl"][0].cpu().numpy()
    assert np.abs(views[0].cam_to_world[:3, 3] - true_T[:3, 3]).max() > 1e-4, "the calibration is off by a draw"


def test_drawer_placing_runs_to_success_from_perception_under_the_boundary(env):
    """Keypoints from the VLM stand-in's pixels on this trial's image (4 px noise), lifted with the
    robot's noisy depth and wrong calibration; steps end on what the robot senses; the judge
    scores each step when it ends. Measured: seeds 10000 and 10001 succeed (planner, IK)."""
    from roboseek_ms.eval.methods import RoboSeekMethod, TrialHooks

    u = env.unwrapped
    method = RoboSeekMethod()
    method.prepare(ENV_ID, "kinova_gen3", u.step_names)
    env.reset(seed=10000)
    judged = {}
    out = method.run_trial(robot_view(env, 10000), u.task_steps, _oracle(env, seed=10000),
                           TrialHooks(None, lambda st, o: judged.__setitem__(st.name, bool(st.success(u)[0]))))
    assert bool(u.evaluate()["success"][0]), judged
    assert [o.name for o in out["steps"]] == u.step_names
    held = {o.name: o.held[0] for o in out["steps"]}
    assert held["grasp_handle"] and held["grasp_banana"] and held["open_drawer"], held
    assert set(out["perceived"]) == {"grasp_handle", "grasp_banana"}


def test_a_grasp_on_nothing_ends_with_nothing_held(env):
    from roboseek_ms.execute.reachers import load_reacher
    from roboseek_ms.execute.runner import run_step

    env.reset(seed=0)
    u = env.unwrapped
    robot = robot_view(env, 0)
    step = u.step_by_name("grasp_banana")
    o, rec = run_step(robot, step, torch.tensor([[0.45, 0.25, 0.05]]), DOWN, load_reacher(robot.facts, "ik"))
    assert o.held == [False] and not bool(rec.held[0])
    assert not bool(step.success(u)[0])


def test_residuals_apply_in_the_perceived_keypoints_frame(env):
    from roboseek_ms.execute.episode import KeypointSource

    env.reset(seed=0)
    u = env.unwrapped
    step = u.step_by_name("grasp_banana")
    robot = robot_view(env, 0)
    p0, q0 = KeypointSource(_oracle(env, pixel_noise=0.0))(robot, step, {})
    p1, q1 = KeypointSource(_oracle(env, pixel_noise=0.0), residuals={"grasp_banana": [0.0, 0.0, 0.01]})(robot, step, {})
    # down-pointing: the keypoint frame's +z is the world's -z
    np.testing.assert_allclose((p1 - p0)[0].numpy(), [0, 0, -0.01], atol=2e-3)
    assert torch.allclose(q0, q1, atol=0.01)  # two camera reads: independent depth noise, the same yaw


def test_a_step_start_restores_the_state_and_memory(env):
    from roboseek_ms.cem.objective import prepare_step_start, rollout_candidates
    from roboseek_ms.execute.reachers import load_reacher
    from roboseek_ms.loop.refine_task import nominal_source

    reacher = load_reacher(robot_view(env).facts, "ik")
    start = prepare_step_start(env, "open_drawer", 10000, reacher, nominal_source(env, _oracle(env, 0.0)))
    assert set(start.memory) == {"grasp_handle"} and start.before[0]["success"]
    row = (start.memory["grasp_handle"].tcp_pos + 0.0)[0]
    row = row - 0.15 * torch.as_tensor(quat_to_matrix(start.memory["grasp_handle"].tcp_quat))[0, :, 2]
    a = rollout_candidates(env, start, reacher, row[None], [0], 0.0, 0)
    b = rollout_candidates(env, start, reacher, row[None], [1], 0.0, 0)
    assert a[0][0] == pytest.approx(b[0][0], abs=2e-3) and a[0][0] > 0.1, (a, b)  # the pull opens the drawer


def test_a_grasp_residual_moves_the_hand_not_the_frames_of_later_steps():
    """A residual CEM learned for a grasp (along a handle's bar, say) shifts where the hand holds
    the object; a step that keeps holding it moves the hand from there, and steps derived later
    take the object's own reference point (measured in sim: a 3.8 cm lateral residual on the
    handle grasp put the banana over the tray's edge in 5 of 20 trials before)."""
    from roboseek_ms.execute.episode import KeypointSource
    from roboseek_ms.execute.runner import StepRecord

    front = torch.tensor([[0.5, 0.5, 0.5, 0.5]])  # TCP z along +x (into the drawer), y up, x along +y
    grasp = _step("open_then_close")
    pull = TaskStep("pull", "banana", "grasp", "closed", reward=lambda e: 0, success=lambda e: 0, frame="s",
                    offset=((0.0, 0.0, -0.15), (1.0, 0.0, 0.0, 0.0)))
    place = TaskStep("place", "banana", "grasp", "release", reward=lambda e: 0, success=lambda e: 0, frame="pull",
                     offset=((0.0, 0.05, 0.1), (1.0, 0.0, 0.0, 0.0)))
    src = KeypointSource(residuals={"s": [0.04, 0.0, 0.0]}, offsets={"pull": pull.offset, "place": place.offset})
    tcp = torch.tensor([[0.70, 0.04, 0.09]])  # the hand closed 4 cm along the bar (world +y) from the handle's point
    memory = {"s": StepRecord("s", tcp, front, tcp, front, torch.tensor([True]))}
    memory["s"].hold_offset = src.hold_offset(grasp, memory)
    np.testing.assert_allclose(memory["s"].frame()[0][0].numpy(), [0.70, 0.0, 0.09], atol=1e-6)
    p, _ = src(None, pull, memory)  # still holding: the hand pulls straight back from where it holds
    np.testing.assert_allclose(p[0].numpy(), [0.55, 0.04, 0.09], atol=1e-6)
    memory["pull"] = StepRecord("pull", p, front, p, front, torch.tensor([True]))
    memory["pull"].hold_offset = src.hold_offset(pull, memory)
    memory["x"] = StepRecord("x", p, front, p, front, torch.tensor([False]))  # a step in between
    q, _ = src(None, place, memory)  # derived from the handle's point, not from the hand's
    np.testing.assert_allclose(q[0].numpy(), [0.65, 0.0, 0.14], atol=1e-6)


@pytest.mark.parametrize("latency", [0, 1, 2, 3])
def test_the_ik_reachers_gain_is_stable_under_its_design_latency(latency):
    """e[t+1] = e[t] - k e[t-L]: the error decays at the reacher's gain for L up to MAX_LATENCY,
    and grows just above the bound (so the bound is the right one)."""
    from roboseek_ms.execute.reachers import MAX_LATENCY, stable_gain

    def final_error(k):
        e = [1.0] * (latency + 1)
        for _ in range(400):
            e.append(e[-1] - k * e[-1 - latency])
        return max(abs(x) for x in e[-20:])

    assert latency <= MAX_LATENCY
    assert final_error(stable_gain()) < 1e-3
    assert final_error(stable_gain(latency, margin=1.05)) > 1.0


class _BlockedArm:
    """A robot whose TCP moves 5 mm per control step toward the reacher's target, stopped by a wall
    at x = ``wall`` (a shut drawer), and the reacher that asks it to."""

    def __init__(self, wall: float):
        from types import SimpleNamespace

        self.num_envs, self.wall, self.facts = 1, wall, SimpleNamespace(gripper_min=0.0)
        self.p, self.target = torch.tensor([[0.40, 0.0, 0.13]]), None

    def tcp_pose(self):
        return self.p.clone(), DOWN.clone()

    def gripper_opening(self):
        return torch.zeros(1)

    def command(self, arm, grip):
        step = self.target - self.p
        self.p = self.p + step * (0.005 / torch.linalg.norm(step).clamp(min=0.005))
        self.p[:, 0] = self.p[:, 0].clamp(max=self.wall)

    def reset(self):
        pass

    def arm_action(self, robot, pos, quat):
        self.target = pos
        return torch.zeros(1, 6)


def test_a_push_end_past_what_stops_the_hand_ends_once_the_hand_is_blocked():
    from roboseek_ms.execute.runner import run_waypoints

    end = torch.tensor([[0.53, 0.0, 0.13]])  # 3 cm past the wall
    for stall, want in ((8, (20, 40)), (0, (50, 50))):
        arm = _BlockedArm(wall=0.50)
        r = run_waypoints(arm, [ex.Waypoint(end, DOWN, ex.CLOSED, 0.005, 50, stall=stall)], arm,
                          torch.ones(1, dtype=torch.bool), budget=200)
        # 20 steps to the wall, then ``stall`` steps gaining nothing; without it the waypoint's 50
        assert want[0] <= int(r["steps"][0]) <= want[1], (stall, int(r["steps"][0]))
    # a hand that keeps gaining is not cut short
    arm = _BlockedArm(wall=1.0)
    r = run_waypoints(arm, [ex.Waypoint(end, DOWN, ex.CLOSED, 0.005, 50, stall=8)], arm,
                      torch.ones(1, dtype=torch.bool), budget=200)
    assert float(torch.linalg.norm(arm.p - end)) <= 0.005


def test_a_registered_package_without_the_keypoint_leaves_the_priors_point(env):
    """A reconstructed package has ``top`` and ``center`` only; a step whose keypoint it cannot
    name (Barbecue's tool point ``bristles`` had no alias: the whole evaluation stopped with
    "package 'basting_brush' has none of the keypoints ['bristles']") keeps the prior's lifted
    point, and the perception record says why."""
    import numpy as np

    from roboseek_ms.execute.episode import KeypointSource
    from roboseek_ms.perception.registration import PackageModel

    env.reset(seed=0)
    u = env.unwrapped
    step = u.step_by_name("grasp_banana")
    robot = robot_view(env, 0)
    pts = np.random.default_rng(0).uniform(-0.05, 0.05, (200, 3))
    model = PackageModel("banana", pts, {"top": np.zeros(3), "center": np.zeros(3)}, 0.1)
    plain = KeypointSource(_oracle(env, pixel_noise=0.0))
    src = KeypointSource(_oracle(env, pixel_noise=0.0), models={"banana": model}, aliases={})
    p0, _ = plain(robot, step, {})
    p1, _ = src(robot, step, {})
    reg = src.perceived["grasp_banana"][0]["registration"]
    assert reg["used"] is False and "none of the keypoints ['grasp']" in reg["failed"], reg
    np.testing.assert_allclose(p1.numpy(), p0.numpy(), atol=3e-3)  # two depth reads


def test_a_fixtures_registration_carries_to_a_later_step_whose_own_does_not_pass(env, monkeypatch):
    """Oven Placing's ``inside`` is hidden behind the arm at place_bread (its registration passed
    in 0 of 10 proxy-real trials, the prior's lifted point 0.3-0.7 m off in 8), while grasp_handle's
    registration of the closed oven passed in 8: a fixture (an articulated package, its root fixed)
    keeps its first passing registration for the keypoints of its root link. A keypoint on a
    moving link, or a package that is not a fixture, is not carried."""
    import numpy as np

    import roboseek_ms.execute.episode as episode
    from roboseek_ms.execute.episode import KeypointSource
    from roboseek_ms.perception.camera import PerceptionFailure
    from roboseek_ms.perception.registration import PackageModel, Registration

    env.reset(seed=0)
    u = env.unwrapped
    step = u.step_by_name("grasp_banana")
    robot = robot_view(env, 0)
    prior, _ = KeypointSource(_oracle(env, pixel_noise=0.0))(robot, step, {})
    prior = prior[0].numpy().astype(float)
    pts = np.random.default_rng(0).uniform(-0.05, 0.05, (200, 3))
    kps = {"grasp": np.zeros(3), "door": np.array([0.0, 0.0, 0.05])}
    pose = np.eye(4)
    pose[:3, 3] = prior + [0.004, 0.0, 0.0]  # 4 mm from the seen surface: the check passes
    calls = []

    def fake_register(model, view, seed_point, names, exclude=None, **kw):
        calls.append(names)
        if len(calls) == 1:
            return Registration(pose, 0.9, 0.002, 0.0)
        raise PerceptionFailure("the arm hides it")

    monkeypatch.setattr(episode, "register", fake_register)
    for fixture, root, carried in ((True, {"grasp"}, True), (False, {"grasp"}, False), (True, {"door"}, False)):
        calls.clear()
        model = PackageModel("banana", pts, kps, 0.1, fixture=fixture, root_keypoints=frozenset(root))
        src = KeypointSource(_oracle(env, pixel_noise=0.0), models={"banana": model}, aliases={})
        p1, _ = src(robot, step, {})
        first = src.perceived["grasp_banana"][0]["registration"]
        assert first["used"] is True and "carried_from" not in first, first
        np.testing.assert_allclose(p1[0].numpy(), pose[:3, 3], atol=1e-5)
        p2, _ = src(robot, replace(step, name="again"), {})
        later = src.perceived["again"][0]["registration"]
        assert later["used"] is False and "the arm hides it" in later["failed"], later
        if carried:
            assert later["carried_from"] == "grasp_banana", later
            np.testing.assert_allclose(p2[0].numpy(), pose[:3, 3], atol=1e-5)
        else:
            assert "carried_from" not in later, (fixture, root, later)
            np.testing.assert_allclose(p2[0].numpy(), prior, atol=3e-3)  # the prior's lifted point stays


def test_a_reconstructed_articulated_package_is_a_fixture_whose_root_keypoints_are_named(tmp_path):
    from roboseek_ms.perception.registration import PackageModel
    from roboseek_ms.reconstruct.objects import make_object
    from roboseek_ms.reconstruct.package import write_package

    for category, fixture in (("oven", True), ("banana", False)):
        d = write_package(make_object(category, 0), tmp_path / category)
        m = PackageModel.from_package(d, n=500)
        assert m.fixture is fixture, category
        if category == "oven":
            assert "inside" in m.root_keypoints and "handle" not in m.root_keypoints, m.root_keypoints
        else:
            assert m.root_keypoints == frozenset(m.keypoints) - {"center_top"}, (m.root_keypoints, m.keypoints)


def test_registration_leaves_the_arm_out_of_the_depth_by_the_robots_own_fk(env, monkeypatch):
    """The hand that holds Barbecue's brush filled the crop around its bristles (fitness
    0.06-0.20, no registration passed): spheres along the arm, from its links' origins by its
    own FK on the encoders, are left out of the depth a registration uses."""
    import numpy as np

    import roboseek_ms.execute.episode as episode
    from roboseek_ms.execute.episode import KeypointSource, arm_spheres
    from roboseek_ms.perception.camera import PerceptionFailure
    from roboseek_ms.perception.registration import PackageModel

    env.reset(seed=0)
    u = env.unwrapped
    robot = robot_view(env, 0)
    links = robot.link_positions()
    assert links.shape[0] == 1 and links.shape[1] >= 8
    tcp, _ = robot.tcp_pose()
    np.testing.assert_allclose(links[0, -1].numpy(), tcp[0].numpy(), atol=3e-3)  # the chain ends at the TCP (encoder noise per read)
    np.testing.assert_allclose(links[0, 0].numpy(), robot.facts.base_pos.numpy(), atol=1e-5)
    spheres = arm_spheres(links, 0.05)
    assert spheres.shape == (1, 4 * (links.shape[1] - 1) + 1, 4) and np.all(spheres[..., 3] == 0.05)
    # every point of the arm's segments lies within a sphere's radius of one
    seg = links[0, 3].numpy() * 0.3 + links[0, 4].numpy() * 0.7
    assert np.linalg.norm(spheres[0, :, :3] - seg, axis=-1).min() <= 0.5 * np.linalg.norm(links[0, 4] - links[0, 3])
    seen = []

    def fake_register(model, view, seed_point, names, exclude=None, **kw):
        seen.append((exclude, kw.get("visibility")))
        raise PerceptionFailure("recorded")

    monkeypatch.setattr(episode, "register", fake_register)
    model = PackageModel("banana", np.zeros((10, 3)), {"grasp": np.zeros(3)}, 0.1)
    step = u.step_by_name("grasp_banana")
    KeypointSource(_oracle(env, pixel_noise=0.0), models={"banana": model}, aliases={})(robot, step, {})
    KeypointSource(_oracle(env, pixel_noise=0.0), models={"banana": model}, aliases={}, self_filter=0.0,
                   visibility=False)(robot, step, {})
    np.testing.assert_allclose(seen[0][0], arm_spheres(links, 0.06)[0], atol=3e-3)
    assert seen[1][0] is None
    assert [v for _, v in seen] == [True, False], "the source passes its visibility to the registration"


def test_a_registration_with_the_arm_excluded_drops_the_points_inside_its_spheres():
    """``register(exclude=...)`` crops the depth points within any sphere before ICP: with a cloud
    that is only a sphere's worth of points, nothing is left to register."""
    import numpy as np

    from roboseek_ms.perception.camera import CameraView, PerceptionFailure
    from roboseek_ms.perception.registration import PackageModel, register

    h, w = 60, 80
    K = np.array([[60.0, 0, w / 2], [0, 60.0, h / 2], [0, 0, 1]])
    cam = np.eye(4)
    cam[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking straight down
    cam[:3, 3] = (0.5, 0.0, 0.5)
    depth = np.full((h, w), 0.48, dtype=np.float32)  # a plate 2 cm above the table under the camera
    view = CameraView(rgb=np.zeros((h, w, 3), np.uint8), depth=depth, K=K, cam_to_world=cam)
    pts = np.random.default_rng(0).uniform(-0.05, 0.05, (400, 3)) * (1, 1, 0)
    model = PackageModel("plate", pts, {"top": np.zeros(3)}, 0.1)
    seed = np.array([0.5, 0.0, 0.02])
    reg = register(model, view, seed, ("top",), crop=0.05)
    assert reg.fitness > 0.5
    with pytest.raises(PerceptionFailure, match="only 0 depth points"):
        register(model, view, seed, ("top",), crop=0.05, exclude=np.array([[0.5, 0.0, 0.02, 0.08]]))

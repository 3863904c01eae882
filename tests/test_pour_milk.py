"""RoboSeek-PourMilk-v1 (Gen3): the layout's reach search, the two steps, the tool point, the
predicates on scripted states (poured 0 % / 100 %, spilled, the cup dropped), the milk in the
state dict, and a scripted solution through the executor (privileged: ground-truth keypoints and
the ground-truth tool point, a test of the task, never a method). The ManiSkill checks of every
registered id are in tests/test_task_registry.py."""

import gymnasium as gym
import pytest
import sapien
import torch

import roboseek_ms  # noqa: F401
from roboseek_ms.execute.runner import StepRecord
from roboseek_ms.perception.geometry import side_quat
from roboseek_ms.tasks.kinova_gen3.pour_milk import (ENV_ID, IN_BOWL, MAX_SPILLED, TOOL_REACH, lift_transition,
                                                     pour_geometry, pour_motion)
from roboseek_ms.tasks.motion import APPROACH_BACKOFF
from roboseek_ms.tasks.steps import step_keypoint_pose
from roboseek_ms.utils.geometry import quat_to_matrix

from reach_search import best_ik, in_fresh_env, run_scripted  # noqa: E402

STEPS = ["grasp_cup", "pour"]
HAND = ("end_effector_link", "robotiq_arg2f_base_link", "tcp")  # what holds the cup (it is in the bowl's air)


def make(world="library", **kw):
    return gym.make(ENV_ID, robot_uids="kinova_gen3", obs_mode="state_dict", world=world, sim_backend="physx_cpu", **kw)


@pytest.fixture(scope="module")
def env():
    e = make()
    yield e
    e.close()


def hold(env):
    a = torch.zeros(env.action_space.shape)
    a[..., -1] = 1.0
    return a


def true_grasp_record(u) -> StepRecord:
    """grasp_cup's record as if the hand had closed exactly at the ground-truth keypoint, with the
    ground-truth lip as its tool point (privileged: the layout search and scripted states only)."""
    gp, gq = step_keypoint_pose(u, "grasp_cup")
    lip, _ = u.keypoint_pose("cup", "lip")
    off = (quat_to_matrix(gq).transpose(-1, -2) @ (lip - gp)[..., None])[..., 0]
    return StepRecord("grasp_cup", gp, gq, gp, gq, torch.ones(len(gp), dtype=torch.bool), tool_offset=off)


def reach_rows(env, seeds=range(6)) -> list:
    """The reach search the layout was found by, kept as a test: over the placements of ``seeds``,
    IK (six starts) on the cup's grasp and its back-off point, the lift's pieces, and every pose of
    the pour (carried upright, the tilt's pieces about the lip, back). Returns rows (seed, point,
    position error m, rotation error rad, arm links within 2 cm of the bowl's cylinder or under
    the table top)."""
    u = env.unwrapped
    poses, where = [], []
    for seed in seeds:
        env.reset(seed=seed)
        gp, gq = step_keypoint_pose(u, "grasp_cup")
        a = quat_to_matrix(gq)[0, :, 2]
        pts = [("grasp back-off", gp[0] - APPROACH_BACKOFF * a, gq[0]), ("grasp", gp[0], gq[0])]
        pts += [(f"lift {i}", w.pos[0], w.quat[0]) for i, w in enumerate(lift_transition(None, gp, gq, None, None, {}))
                if not w.hold]
        ip, iq = step_keypoint_pose(u, "pour")
        pts += [(f"pour {i}", w.pos[0], w.quat[0]) for i, w in enumerate(pour_motion(ip, iq, {"grasp_cup": true_grasp_record(u)}))
                if not w.hold]
        poses += [(p, q) for _, p, q in pts]
        bowl = u.bowl.pose.p[0].double()
        where += [(seed, name, bowl, u.bowl_radius, u.bowl_height) for name, _, _ in pts]
    model, q, pe, re = best_ik("kinova_gen3", poses)
    links = model.chain.forward(q, all_links=True)
    rows = []
    for i, (seed, point, bowl, rb, hb) in enumerate(where):
        hit = []
        for name, T in links.items():
            if name in HAND or name == model.chain.root:
                continue
            p = T[i, :3, 3]
            near_bowl = float(torch.linalg.norm(p[:2] - bowl[:2])) < rb + 0.02 and float(p[2]) < hb + 0.02
            if near_bowl or float(p[2]) < 0.0:
                hit.append(name)
        rows.append((seed, point, float(pe[i]), float(re[i]), hit))
    return rows


@pytest.fixture(scope="module")
def reach_search(env):
    return reach_rows(env)


def _misses(rows, points):
    return [(s, n, round(pe * 1e3, 1), round(re, 3), hit) for s, n, pe, re, hit in rows
            if n.split(" ")[0] in points and not (pe < 0.005 and re < 0.05 and not hit)]


def test_layout_the_gen3_reaches_the_cup_the_lift_and_the_whole_pour(reach_search):
    points = ("grasp", "lift", "pour")
    assert not _misses(reach_search, points), _misses(reach_search, points)


def test_both_worlds_build_reset_and_expose_the_two_steps(env):
    real = make("proxy-real")
    try:
        for e in (env, real):
            u = e.unwrapped
            assert u.step_names == STEPS
            assert u.step_by_name("pour").tool == ("cup", "lip")
            obs, info = e.reset(seed=0)
            assert set(obs["extra"]) >= {"tcp_pose", "cup_pose", "bowl_pose", "milk_in_bowl"}
            assert not bool(info["success"][0]) and float(info["milk_in_cup"][0]) == 1.0
            gp, gq = u.keypoint_pose("cup", "side_grasp")
            R = quat_to_matrix(gq)[0]
            assert abs(float(R[2, 1])) < 1e-5 and abs(float(R[2, 2])) < 1e-5, "closing and approach level"
            torch.testing.assert_close(gq[0], torch.as_tensor(side_quat(gp[0].numpy()), dtype=torch.float32),
                                       atol=1e-5, rtol=0)  # the perception rule gives the same grasp
            lip, _ = u.keypoint_pose("cup", "lip")
            cup, bowl = u.cup.pose.p[0], u.bowl.pose.p[0]
            assert float(lip[0, 2]) == pytest.approx(u.cup_height, abs=2e-3)
            assert float(torch.linalg.norm(lip[0, :2] - cup[:2])) == pytest.approx(u.cup_radius, abs=1e-4)
            to_bowl = (bowl - cup)[:2] / torch.linalg.norm((bowl - cup)[:2])
            assert float(((lip[0, :2] - cup[:2]) / u.cup_radius * to_bowl).sum()) > 0.999, "the lip faces the bowl"
        phys = real.unwrapped.world_params["physics"]
        assert set(phys) >= {"friction_scale", "mass_scale", "milk_friction_scale", "milk_mass_scale"}
        assert 0.8 <= phys["milk_friction_scale"][0] <= 1.2
    finally:
        real.close()


def test_predicates_on_scripted_states(env):
    """Poured 0 % (at reset), 100 % (the milk teleported into the bowl, the cup upright on the
    table), half of it spilled on the table, and the cup knocked over: success only for the first
    pour with the cup standing."""
    u = env.unwrapped
    env.reset(seed=3)
    info = u.get_info()
    assert float(info["milk_in_bowl"][0]) == 0.0 and float(info["milk_spilled"][0]) == 0.0
    assert not bool(info["step_success/pour"][0]) and not bool(info["success"][0])
    bowl = u.bowl.pose.p[0]
    in_bowl = u.milk.layout(bowl[:2].tolist(), u.bowl_radius / 2, float(bowl[2]) + 0.009, seed=0)
    u.milk.set_positions(in_bowl[None])
    for _ in range(10):
        env.step(hold(env))
    info = u.get_info()
    assert float(info["milk_in_bowl"][0]) == 1.0 and float(info["milk_spilled"][0]) == 0.0
    assert bool(info["step_success/pour"][0]) and bool(info["cup_not_dropped"][0]) and bool(info["success"][0])
    # half of it on the table behind the cup, away from the bowl
    pos = u.milk.positions().clone()
    k = torch.arange(50)
    pos[0, ::2, 0] = 0.25 + 0.012 * (k % 10)
    pos[0, ::2, 1] = -0.35 + 0.012 * (k // 10)
    pos[0, ::2, 2] = 0.004
    u.milk.set_positions(pos)
    info = u.get_info()
    assert float(info["milk_in_bowl"][0]) == 0.5 and float(info["milk_spilled"][0]) == 0.5
    assert not bool(info["step_success/pour"][0]) and not bool(info["success"][0])
    # all back in the bowl, the cup lying on its side, not held: dropped
    u.milk.set_positions(torch.as_tensor(in_bowl, dtype=torch.float32)[None])
    c = u.cup.pose.p[0].tolist()
    u.cup.set_pose(sapien.Pose([c[0], c[1], 0.04], [0.7071068, 0.7071068, 0.0, 0.0]))
    info = u.get_info()
    assert float(info["milk_in_bowl"][0]) == 1.0 and not bool(info["cup_not_dropped"][0])
    assert not bool(info["success"][0])


def test_the_milk_is_in_the_state_dict(env):
    u = env.unwrapped
    env.reset(seed=4)
    state = u.get_state_dict()
    assert {f"milk_{i}" for i in range(100)} <= set(state["actors"])
    before = u.milk.positions().clone()
    u.milk.set_positions(before + torch.tensor([0.0, 0.0, 0.2]))
    assert not torch.allclose(u.milk.positions(), before)
    u.set_state_dict(state)
    torch.testing.assert_close(u.milk.positions(), before)


def scripted_solution(env, seed: int) -> dict:
    """PRIVILEGED (tests only, never a method): the executor under the boundary with the env's
    ground-truth keypoints and the ground-truth lip as the tool point, the IK reacher. Returns the
    judge's verdicts."""
    u, judged, out, info = run_scripted(env, seed)
    return {"success": bool(info["success"][0]), "steps": judged, "in_bowl": float(info["milk_in_bowl"][0]),
            "spilled": float(info["milk_spilled"][0]), "tool": out["memory"]["grasp_cup"].tool_offset}


def fresh_scripted_solution(seed: int) -> dict:
    return in_fresh_env(make, scripted_solution, seed)


def test_scripted_solution_pours_on_one_seed():
    """Seed 1 (library world, the IK reacher): the cup grasped, the lip measured in the hand (up
    and out from the TCP by about the cup's rim), the milk poured."""
    r = fresh_scripted_solution(1)
    tool = r["tool"][0]
    assert 0.03 < float(-tool[0]) < 0.045, "the lip above the TCP (the TCP's x points down)"
    assert 0.025 < float(torch.linalg.norm(tool[1:])) < 0.04, "and a cup's radius out from it"
    assert r["steps"] == {"grasp_cup": True, "pour": True}, r
    assert r["success"] and r["in_bowl"] >= IN_BOWL and r["spilled"] <= MAX_SPILLED, r


@pytest.mark.seeds20
@pytest.mark.slow
def test_scripted_solution_succeeds_on_19_of_20_seeds():
    """The privileged scripted solution over seeds 0-19 (library world): goal 95 %. Measured: 20 of
    20 (at least 96 % in the bowl, at most 4 % spilled), 168 s for the 20 on a shared 2-core CPU."""
    results = {seed: fresh_scripted_solution(seed) for seed in range(20)}
    failed = {s: {k: v for k, v in r.items() if k != "tool"} for s, r in results.items() if not r["success"]}
    assert len(failed) <= 1, failed


def test_the_sim_world_builds_from_packages_with_only_top_and_center_keypoints(tmp_path):
    """A reconstructed package carries ``top`` and ``center`` only (reconstruct/build.py): the
    containers' radius, height and axis then come from their collision surface, and the grasp
    and the bowl's point from ``center``. Here the library's packages stripped to those two."""
    import json
    import shutil

    from roboseek_ms.tasks.world import library_packages

    lib = library_packages(("cup", "bowl"))
    packages = {}
    for name, src in lib.items():
        dst = tmp_path / name
        shutil.copytree(src, dst)
        meta = json.loads((dst / "asset.json").read_text())
        top = max(v["position"][2] for v in meta["keypoints"].values())
        meta["keypoints"] = {"top": {"link": name, "position": [0.0, 0.0, top]},
                             "center": {"link": name, "position": [0.0, 0.0, 0.03]}}
        (dst / "asset.json").write_text(json.dumps(meta))
        packages[name] = dst
    sim = make("sim", packages=packages)
    ref = make()
    try:
        s, r = sim.unwrapped, ref.unwrapped
        sim.reset(seed=2)
        ref.reset(seed=2)
        assert s.cup_radius == pytest.approx(r.cup_radius, abs=0.002)
        assert s.cup_height == pytest.approx(r.cup_height, abs=0.002)
        assert s.bowl_radius == pytest.approx(r.bowl_radius, abs=0.002)
        info = s.get_info()
        assert float(info["milk_in_cup"][0]) == 1.0 and float(info["milk_spilled"][0]) == 0.0
        gp, _ = s.keypoint_pose("cup", "side_grasp")
        assert float(gp[0, 2]) == pytest.approx(0.03, abs=2e-3)
    finally:
        sim.close()
        ref.close()


def test_the_keypoint_source_perceives_the_tool_point_like_a_keypoint(env):
    """Under the boundary the lip is a pixel on the robot's own view, lifted with its own depth:
    the pointer is asked for the cup's ``lip`` under the pseudo step ``pour:tool`` (its answers
    and CEM's residual are keyed so). The lip faces the bowl, away from the task camera: its
    true pixel lifted lands on the table behind the cup (seed 5: 11 cm off), and the pour falls
    back on the nominal lip for a point further than TOOL_REACH from the TCP."""
    from roboseek_ms.execute.episode import KeypointSource
    from roboseek_ms.execute.robot import robot_view
    from roboseek_ms.perception.camera import project

    u = env.unwrapped
    env.reset(seed=5)
    lip, _ = u.keypoint_pose("cup", "lip")
    asked = []

    class TruePixel:  # PRIVILEGED test stub: the lip projected with the robot's own camera
        def pixel(self, step, view, env_index=0):
            asked.append((step.name, step.object, step.keypoint))
            return project(lip[env_index].numpy()[None], view)[0][0]

    src = KeypointSource(pointer=TruePixel())
    robot = robot_view(env, 5)
    p = src.tool_point(robot, u.step_by_name("pour"), {})
    assert asked == [("pour:tool", "cup", "lip")]
    assert p.shape == (1, 3) and "pour:tool" in src.perceived
    assert float(torch.linalg.norm(p[0] - lip[0])) > 0.05 and float(p[0, 2]) < 0.01, "on the table"
    # that point as the grasp's tool point: the pour's pivot is the nominal lip's, not it
    rec = true_grasp_record(u)
    gp, gq = rec.tcp_pos, rec.tcp_quat
    far = (quat_to_matrix(gq).transpose(-1, -2) @ (p - gp)[..., None])[..., 0]
    assert float(torch.linalg.norm(far)) > TOOL_REACH
    ip, _ = step_keypoint_pose(u, "pour")
    nominal = pour_geometry(ip, {"grasp_cup": StepRecord("grasp_cup", gp, gq, gp, gq, rec.held)})
    measured = pour_geometry(ip, {"grasp_cup": StepRecord("grasp_cup", gp, gq, gp, gq, rec.held, tool_offset=far)})
    torch.testing.assert_close(measured[0], nominal[0])
    truth = pour_geometry(ip, {"grasp_cup": rec})
    assert float(torch.linalg.norm(truth[0] - nominal[0])) < 0.02, "the nominal lip is near the true one"

"""RoboSeek-OvenPlacing-v1 (Gen3): the layout's reach search, the four steps, predicates on scripted
states (door shut / open, bread out / in), and a scripted solution through the executor
(privileged: ground-truth keypoints, a test of the task, never a method). The ManiSkill checks of
every registered id are in tests/test_task_registry.py."""


import gymnasium as gym
import pytest
import sapien
import torch

import roboseek_ms  # noqa: F401
from roboseek_ms.tasks.kinova_gen3.oven_placing import DOOR_OPEN, ENV_ID, OPEN_ENOUGH, OPEN_TARGET
from roboseek_ms.tasks.motion import APPROACH_BACKOFF, arc
from roboseek_ms.tasks.steps import step_keypoint_pose
from roboseek_ms.utils.geometry import quat_to_matrix

from reach_search import best_ik, in_fresh_env, run_scripted  # noqa: E402

STEPS = ["grasp_handle", "open_door", "grasp_bread", "place_bread"]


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


def reach_rows(env, seeds=range(6)) -> list:
    """The reach search the layout was found by, kept as tests: over the placements of ``seeds``,
    IK (six starts) on each step's keypoint and the points of its motion: the handle and its
    back-off point, the arc's pieces to the opened handle, the bread and its back-off point, the
    release's start and the line in to the release point. Returns rows (seed, point, position
    error m, rotation error rad, links within 3 cm of the oven's top, floor, side or back boards:
    the hand reaches into the cavity to let go)."""
    from roboseek_ms.tasks.kinova_gen3.oven_placing import place_motion

    u = env.unwrapped
    poses, where = [], []
    D, W, H = u.packages["oven"]["size"]
    for seed in seeds:
        env.reset(seed=seed)
        hp, hq = step_keypoint_pose(u, "grasp_handle")
        a = quat_to_matrix(hq)[0, :, 2]
        pts = [("handle back-off", hp[0] - APPROACH_BACKOFF * a, hq[0]), ("handle", hp[0], hq[0])]
        op, oq = u.keypoint_pose("oven", "handle_open")
        pts += [(f"arc {i}", w.pos[0], w.quat[0]) for i, w in enumerate(arc(hp, hq, op, oq, -1.0))]
        bp, bq = step_keypoint_pose(u, "grasp_bread")
        pts += [("bread back-off", bp[0] - APPROACH_BACKOFF * quat_to_matrix(bq)[0, :, 2], bq[0]), ("bread", bp[0], bq[0])]
        mp, mq = step_keypoint_pose(u, "place_bread")
        pts += [(f"place {i}", w.pos[0], w.quat[0]) for i, w in enumerate(place_motion(mp, mq, {})) if not w.hold]
        poses += [(p, q) for _, p, q in pts]
        carcass = u.oven.pose.to_transformation_matrix()[0].double()
        where += [(seed, name, carcass) for name, _, _ in pts]
    model, q, pe, re = best_ik("kinova_gen3", poses)
    links = model.chain.forward(q, all_links=True)
    rows = []
    for i, (seed, point, C) in enumerate(where):
        inside = []
        for name, T in links.items():
            if name in ("tcp",):
                continue
            x, y, z = torch.linalg.solve(C, torch.cat([T[i, :3, 3], torch.ones(1, dtype=torch.float64)]))[:3].tolist()
            walls = z > H - 0.03 or z < 0.05 or abs(y) > W / 2 - 0.03 or x > D / 2 - 0.03  # top, floor, sides, back
            if abs(x) < D / 2 and abs(y) < W / 2 and 0 < z < H + 0.01 and walls:
                inside.append(name)
        rows.append((seed, point, float(pe[i]), float(re[i]), inside))
    return rows


@pytest.fixture(scope="module")
def reach_search(env):
    return reach_rows(env)


def _misses(rows, points):
    return [(s, n, round(pe * 1e3, 1), round(re, 3), inside) for s, n, pe, re, inside in rows
            if n.split(" ")[0] in points and not (pe < 0.005 and re < 0.05 and not inside)]


def test_layout_the_gen3_reaches_the_handle_and_the_whole_arc(reach_search):
    assert not _misses(reach_search, ("handle", "arc")), _misses(reach_search, ("handle", "arc"))


def test_layout_the_gen3_reaches_the_bread_and_the_release_in_the_oven(reach_search):
    points = ("bread", "place")
    assert not _misses(reach_search, points), _misses(reach_search, points)


def scripted_solution(env, seed: int) -> dict:
    """PRIVILEGED (tests only, never a method): the executor under the boundary with the env's
    ground-truth keypoints for the perceived steps and the task's nominal offsets for the derived
    one, the IK reacher. Returns the judge's verdicts."""
    u, judged, out, info = run_scripted(env, seed, derived="nominal")
    return {"success": bool(info["success"][0]), "steps": judged, "door": float(u.door_angle[0])}


def test_both_worlds_build_reset_and_expose_the_four_steps(env):
    real = make("proxy-real")
    try:
        for e in (env, real):
            u = e.unwrapped
            assert u.step_names == STEPS
            obs, info = e.reset(seed=0)
            assert set(obs["extra"]) >= {"tcp_pose", "door_angle", "bread_pose", "handle_pose"}
            assert not bool(info["success"][0]) and not bool(info["bread_in_oven"][0])
            assert float(u.door_angle[0]) == pytest.approx(0.0, abs=1e-4)
            handle, hq = u.keypoint_pose("oven", "handle")
            approach = quat_to_matrix(hq)[0, :, 2]
            assert 0.45 < -float(approach[2]) < 0.55, "pitched down 0.52 rad about the bar"
            opened, _ = u.keypoint_pose("oven", "handle_open")
            assert float(opened[0, 0]) < float(handle[0, 0]) - 0.05 and float(opened[0, 2]) < float(handle[0, 2])
        assert real.unwrapped.world_params["world"] == "proxy-real"
        assert set(real.unwrapped.world_params["physics"]) >= {"friction_scale", "mass_scale"}
    finally:
        real.close()
    with pytest.raises(ValueError, match=r"runs on \['kinova_gen3'\].*'piper'"):
        gym.make(ENV_ID, robot_uids="piper", obs_mode="state_dict", sim_backend="physx_cpu")


def test_the_handle_open_keypoint_is_the_handle_carried_about_the_hinge(env):
    """The derived keypoint at the door's own angle is the handle itself; teleported to
    OPEN_TARGET the handle is where the keypoint was."""
    u = env.unwrapped
    env.reset(seed=2)
    target, tq = u.keypoint_pose("oven", "handle_open")
    u.set_door_angle(OPEN_TARGET)
    env.step(hold(env))
    now, nq = u.keypoint_pose("oven", "handle")
    torch.testing.assert_close(now, target, atol=0.01, rtol=0)
    assert float((nq * tq).sum().abs()) > 0.995


def test_predicates_on_scripted_states(env):
    """Door shut / open, bread out / in, let go: success only with the door open and the bread
    inside."""
    u = env.unwrapped
    env.reset(seed=3)
    info = u.get_info()
    assert not bool(info["door_open"][0]) and not bool(info["step_success/open_door"][0])
    assert not bool(info["bread_in_oven"][0]) and not bool(info["success"][0])
    # the bread inside, the door shut: not a success
    inside, _ = u.keypoint_pose("oven", "inside")
    p = u.bread.pose
    u.bread.set_pose(sapien.Pose([float(inside[0, 0]), float(inside[0, 1]), 0.045], p.q[0].tolist()))
    info = u.get_info()
    assert bool(info["bread_in_oven"][0]) and not bool(info["success"][0])
    # the door open: success, and it stays open under physics (at its stop)
    u.set_door_angle(DOOR_OPEN + 0.2)
    for _ in range(10):
        env.step(hold(env))
    info = u.get_info()
    assert bool(info["step_success/open_door"][0]) and float(u.door_angle[0]) > DOOR_OPEN
    assert bool(info["bread_in_oven"][0]) and bool(info["success"][0])
    # a door left at rest just past the open step's threshold stays there (the joint's friction;
    # pulled, it keeps falling to its stop): the step done, the task's door not yet open
    u.set_door_angle(OPEN_ENOUGH + 0.05)
    for _ in range(20):
        env.step(hold(env))
    info = u.get_info()
    assert OPEN_ENOUGH < float(u.door_angle[0]) < DOOR_OPEN
    assert bool(info["step_success/open_door"][0]) and not bool(info["door_open"][0]) and not bool(info["success"][0])
    # the bread back on the table beside the oven: out
    u.bread.set_pose(sapien.Pose([0.45, -0.3, 0.002]))
    info = u.get_info()
    assert not bool(info["bread_in_oven"][0]) and not bool(info["success"][0])
    # a shut door stays shut (its centre of mass behind the hinge)
    u.set_door_angle(0.0)
    for _ in range(20):
        env.step(hold(env))
    assert float(u.door_angle[0]) < 0.05 and not bool(u.get_info()["door_open"][0])


def fresh_scripted_solution(seed: int) -> dict:
    return in_fresh_env(make, scripted_solution, seed)


def test_scripted_solution_opens_the_oven_and_places_the_bread_on_seed_0():
    """One seed of the privileged scripted solution in the suite (the 20 seeds: ``seeds20``)."""
    r = fresh_scripted_solution(0)
    assert r["success"], r


@pytest.mark.seeds20
@pytest.mark.slow
def test_scripted_solution_succeeds_on_19_of_20_seeds():
    """The privileged scripted solution. Measured (library world, seeds 0-19, the IK reacher): 19
    of 20 succeed, 5 to 35 s an episode (239 s in all) on a shared 2-core CPU. The failure (seed
    13): the bread grasp missed."""
    results = {seed: fresh_scripted_solution(seed) for seed in range(20)}
    failed = {s: r for s, r in results.items() if not r["success"]}
    assert len(failed) <= 1, failed

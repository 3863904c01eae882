"""RoboSeek-MicrowavePlacing-v1 (Piper): the layout's reach search, the five steps, predicates on
scripted states (door shut / pulled / open, onigiri in / on the plate), and a scripted solution
through the executor (privileged: ground-truth keypoints, a test of the task, never a method).
The ManiSkill checks of every registered id are in tests/test_task_registry.py."""

from types import SimpleNamespace

import gymnasium as gym
import pytest
import sapien
import torch

import roboseek_ms  # noqa: F401
from roboseek_ms.tasks.motion import APPROACH_BACKOFF
from roboseek_ms.tasks.piper.microwave_placing import DOOR_OPEN, ENV_ID, PULL_ENOUGH, PULL_TARGET, PUSH_TARGET
from roboseek_ms.tasks.steps import step_keypoint_pose
from roboseek_ms.utils.geometry import quat_to_matrix

from reach_search import best_ik, in_fresh_env, run_scripted  # noqa: E402

STEPS = ["grasp_handle", "open_door", "push_door", "grasp_onigiri", "place_onigiri"]


def make(world="library", **kw):
    return gym.make(ENV_ID, robot_uids="piper", obs_mode="state_dict", world=world, sim_backend="physx_cpu", **kw)


@pytest.fixture(scope="module")
def env():
    e = make()
    yield e
    e.close()


def hold(env):
    a = torch.zeros(env.action_space.shape)
    a[..., -1] = 1.0
    return a


def _door_pose(u, angle: float) -> torch.Tensor:
    """[4, 4] the door link's world pose at door ``angle`` (the carcass's pose turned about the hinge)."""
    from roboseek_ms.utils.geometry import axis_angle_to_quat

    dm = u.door_model
    C = u.microwave.pose.to_transformation_matrix()[0].double()
    axis = torch.as_tensor(dm.axis, dtype=torch.float64)
    R = quat_to_matrix(axis_angle_to_quat(axis[None], torch.tensor([angle], dtype=torch.float64)))[0]
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = R
    T[:3, 3] = torch.as_tensor(dm.origin, dtype=torch.float64)
    return C @ T


def reach_rows(env, seeds=range(6)) -> list:
    """The reach search the layout was found by, kept as tests: over the placements of ``seeds``,
    IK (six starts) on each step's keypoint and the points of its motion, as the task's own
    motion functions give them from the robot's records (here the ground-truth keypoints): the
    handle and its back-off point, the arc's pieces to the pulled handle, the way round the door's
    free edge to its inner side, the push along the arc about the hinge, the onigiri's back-off point, the line in
    and the grasp (door open), the way out of the cavity, the point over the plate and the
    release. Returns rows (seed, point, position error m, rotation error rad, what a link origin
    or the fingers' middle lies in: the carcass's boards, the door at its angle then)."""
    from roboseek_ms.tasks.motion import arc
    from roboseek_ms.tasks.objects import surface_points
    from roboseek_ms.tasks.piper.microwave_placing import (carry_points, door_from_records, edge_points, onigiri_grasp_motion,
                                                           push_points, push_quat, release_points)

    u = env.unwrapped
    poses, where = [], []
    D, W, H = u.microwave_size
    lo, hi = (x.double().clone() for x in u._cavity)
    lo[0] = -D / 2 - 0.01  # the cavity is open at the front
    for seed in seeds:
        env.reset(seed=seed)
        carcass = u.microwave.pose.to_transformation_matrix()[0].double()
        hp, hq = step_keypoint_pose(u, "grasp_handle")
        a = quat_to_matrix(hq)[0, :, 2]
        pts = [("handle back-off", hp[0] - APPROACH_BACKOFF * a, hq[0], 0.0, True), ("handle", hp[0], hq[0], 0.0, True)]
        op, oq = u.keypoint_pose("microwave", "handle_open")
        w = arc(hp, hq, op, oq, -1.0)
        pts += [(f"arc {i}", x.pos[0], x.quat[0], PULL_TARGET * (i + 1) / len(w), True) for i, x in enumerate(w)]
        memory = {"grasp_handle": SimpleNamespace(tcp_pos=hp, tcp_quat=hq), "open_door": SimpleNamespace(tcp_pos=op, tcp_quat=oq)}
        pe, _ = step_keypoint_pose(u, "push_door")
        door = door_from_records(memory, pe)
        for n, p in edge_points(door)[:2]:
            pts.append((f"edge {n}", p[0], oq[0], PULL_TARGET, False))
        for n, p in edge_points(door)[2:]:
            pts.append((f"edge {n}", p[0], push_quat(p)[0], PULL_TARGET, False))
        push = push_points(pe, memory)
        n_arc = sum(1 for n, _ in push if n.startswith("arc"))
        for n, p in push:
            k = int(n.split(" ")[1]) if n.startswith("arc") else 0
            # the door where the push has it then: the pull's angle until the fingers meet it
            ang = PULL_TARGET + (PUSH_TARGET - PULL_TARGET) * max(0.0, (k - 2) / max(n_arc - 2, 1))
            pts.append((f"push {n}", p[0], push_quat(p)[0], ang, False))
        u.set_door_angle(PUSH_TARGET)
        bp, bq = step_keypoint_pose(u, "grasp_onigiri")
        motion = [x for x in onigiri_grasp_motion(bp, bq, {}) if not x.hold]
        pts += [(f"onigiri {i}", x.pos[0], x.quat[0], PUSH_TARGET, False) for i, x in enumerate(motion)]
        g = motion[-1]
        pts += [(f"carry {n}", p[0], g.quat[0], PUSH_TARGET, False) for n, p in carry_points(g.pos, g.quat)]
        pc, pq = step_keypoint_pose(u, "place_onigiri")
        memory["grasp_onigiri"] = SimpleNamespace(tcp_pos=g.pos, tcp_quat=g.quat)
        pts += [(n, p[0], q[0], PUSH_TARGET, False) for n, p, q in release_points(pc, pq, memory)]
        u.set_door_angle(0.0)
        poses += [(p, q) for _, p, q, _, _ in pts]
        where += [(seed, name, carcass, _door_pose(u, ang), holds) for name, _, _, ang, holds in pts]
    model, q, perr, rerr = best_ik("piper", poses)
    links = model.chain.forward(q, all_links=True)
    tcp = links["tcp"]
    rows = []
    dm = u.door_model
    door_pts = torch.as_tensor(surface_points(u.packages["microwave"], dm.link_name), dtype=torch.float64)
    dlo, dhi = door_pts.min(0).values, door_pts.max(0).values
    for i, (seed, point, C, Dr, holds) in enumerate(where):
        inside = []
        probes = {n: T[i, :3, 3] for n, T in links.items() if n != "tcp"}
        probes["fingers"] = tcp[i, :3, 3] - 0.04 * tcp[i, :3, 2]
        for name, x in probes.items():
            h = torch.cat([x, torch.ones(1, dtype=torch.float64)])
            p = torch.linalg.solve(C, h)[:3]
            in_box = bool((p[0].abs() < D / 2) & (p[1].abs() < W / 2) & (p[2] > 0) & (p[2] < H))
            in_cavity = bool(((p >= lo) & (p <= hi)).all())
            if in_box and not in_cavity:
                inside.append(name)
            if holds and name in ("link7", "link8", "fingers"):
                continue  # the fingers round the handle
            p = torch.linalg.solve(Dr, h)[:3]
            if bool(((p > dlo - 0.005) & (p < dhi + 0.005)).all()):
                inside.append(name + " (door)")
        rows.append((seed, point, float(perr[i]), float(rerr[i]), inside))
    return rows


@pytest.fixture(scope="module")
def reach_search(env):
    return reach_rows(env)


def _misses(rows, points):
    return [(s, n, round(pe * 1e3, 1), round(re, 3), inside) for s, n, pe, re, inside in rows
            if n.split(" ")[0] in points and not (pe < 0.005 and re < 0.05 and not inside)]


def test_layout_the_piper_reaches_the_handle_and_the_pull_along_the_arc(reach_search):
    assert not _misses(reach_search, ("handle", "arc")), _misses(reach_search, ("handle", "arc"))


def test_layout_the_piper_comes_round_the_free_edge_and_pushes_the_door_open(reach_search):
    assert not _misses(reach_search, ("edge", "push")), _misses(reach_search, ("edge", "push"))


def test_layout_the_piper_reaches_the_onigiri_in_the_cavity_and_the_plate(reach_search):
    points = ("onigiri", "carry", "over", "release")
    assert not _misses(reach_search, points), _misses(reach_search, points)


def test_both_worlds_build_reset_and_expose_the_five_steps(env):
    real = make("proxy-real")
    try:
        for e in (env, real):
            u = e.unwrapped
            assert u.step_names == STEPS
            obs, info = e.reset(seed=0)
            assert set(obs["extra"]) >= {"tcp_pose", "door_angle", "onigiri_pose", "handle_pose", "plate_pose"}
            assert not bool(info["success"][0]) and bool(info["onigiri_in_microwave"][0])
            assert float(u.door_angle[0]) == pytest.approx(0.0, abs=1e-4)
            handle, hq = u.keypoint_pose("microwave", "handle")
            R = quat_to_matrix(hq)[0]
            assert 0.8 < -float(R[2, 2]) < 0.87, "pitched down 1.0 rad"
            assert abs(float(R[2, 1])) < 1e-4, "the fingers close level across the vertical bar"
            opened, _ = u.keypoint_pose("microwave", "handle_open")
            assert float(opened[0, 0]) < float(handle[0, 0]) - 0.1, "the pulled handle comes toward the robot"
            gp, gq = u.keypoint_pose("onigiri", "grasp")
            assert abs(float(quat_to_matrix(gq)[0, 2, 1])) < 1e-4 and float(gp[0, 2]) < 0.08
        assert real.unwrapped.world_params["world"] == "proxy-real"
        assert set(real.unwrapped.world_params["physics"]) >= {"friction_scale", "mass_scale"}
    finally:
        real.close()
    with pytest.raises(ValueError, match=r"runs on \['piper'\].*'kinova_gen3'"):
        gym.make(ENV_ID, robot_uids="kinova_gen3", obs_mode="state_dict", sim_backend="physx_cpu")


def test_the_derived_keypoints_are_the_handle_and_the_push_carried_about_the_hinge(env):
    """handle_open at the door's own angle is the handle itself: teleported to PULL_TARGET the
    handle is where the keypoint was; the nominal offsets of the plan land within a few cm of
    the ground truth on the library microwave."""
    from roboseek_ms.tasks.piper.microwave_placing import nominal_pull_offset, nominal_push_offset
    from roboseek_ms.utils.geometry import quat_mul

    u = env.unwrapped
    env.reset(seed=2)
    target, tq = u.keypoint_pose("microwave", "handle_open")
    hp, hq = u.keypoint_pose("microwave", "handle")
    push, _ = u.keypoint_pose("microwave", "push_end")
    # the plan's offsets, composed with the ground-truth grasp
    (op, oq), (pp, _) = nominal_pull_offset(), nominal_push_offset()
    R = quat_to_matrix(hq)[0]
    p1 = hp[0] + R @ torch.tensor(op)
    q1 = quat_mul(hq, torch.tensor([oq]))
    assert float(torch.linalg.norm(p1 - target[0])) < 0.02
    p2 = p1 + quat_to_matrix(q1)[0] @ torch.tensor(pp)
    assert float(torch.linalg.norm(p2 - push[0])) < 0.03
    u.set_door_angle(PULL_TARGET)
    env.step(hold(env))
    now, nq = u.keypoint_pose("microwave", "handle")
    torch.testing.assert_close(now, target, atol=0.01, rtol=0)
    assert float((nq * tq).sum().abs()) > 0.995


def test_predicates_on_scripted_states(env):
    """Door shut / pulled / open, the onigiri in the cavity / on the plate / on the table: success
    only on the plate, out of the cavity and let go."""
    u = env.unwrapped
    env.reset(seed=3)
    info = u.get_info()
    assert bool(info["onigiri_in_microwave"][0]) and not bool(info["step_success/open_door"][0])
    assert not bool(info["door_open"][0]) and not bool(info["success"][0])
    u.set_door_angle(PULL_ENOUGH + 0.1)
    for _ in range(10):  # a side-hinged door stays where it is left
        env.step(hold(env))
    info = u.get_info()
    assert bool(info["step_success/open_door"][0]) and not bool(info["step_success/push_door"][0])
    assert PULL_ENOUGH < float(u.door_angle[0]) < DOOR_OPEN
    u.set_door_angle(PUSH_TARGET)
    env.step(hold(env))
    info = u.get_info()
    assert bool(info["step_success/push_door"][0]) and bool(info["door_open"][0])
    assert bool(info["onigiri_in_microwave"][0]) and not bool(info["success"][0])
    # onto the plate's centre: success
    pc, _ = u.keypoint_pose("plate", "center")
    p = u.onigiri.pose
    u.onigiri.set_pose(sapien.Pose([float(pc[0, 0]), float(pc[0, 1]), float(pc[0, 2]) + 0.005], p.q[0].tolist()))
    for _ in range(10):
        env.step(hold(env))
    info = u.get_info()
    assert not bool(info["onigiri_in_microwave"][0]) and bool(info["onigiri_on_plate"][0])
    assert bool(info["step_success/place_onigiri"][0]) and bool(info["success"][0])
    # on the table beside the plate: not a success
    u.onigiri.set_pose(sapien.Pose([0.25, 0.2, 0.001]))
    info = u.get_info()
    assert not bool(info["onigiri_on_plate"][0]) and not bool(info["success"][0])
    # the door shut again: not open, not grasped
    u.set_door_angle(0.0)
    info = u.get_info()
    assert not bool(info["door_open"][0]) and not bool(info["step_success/grasp_handle"][0])


def _chord(mesh, at, direction) -> float:
    """Length of the line through ``at`` along ``direction`` inside the convex ``mesh``."""
    import numpy as np

    lo, hi = -np.inf, np.inf
    for n, v in zip(mesh.face_normals, mesh.vertices[mesh.faces[:, 0]]):
        a, b = float(n @ direction), float(n @ (v - at))  # n . (at + s dir - v) <= 0
        if abs(a) < 1e-12:
            assert b >= -1e-9, "the keypoint lies outside the onigiri"
        elif a > 0:
            hi = min(hi, b / a)
        else:
            lo = max(lo, b / a)
    return hi - lo


@pytest.mark.parametrize("seed", range(8))
def test_the_onigiri_grasp_closes_level_across_its_width_within_the_pipers_stroke(seed):
    """The library fix: the onigiri's grasp keypoint closes the fingers level across the
    triangle's width (3.6-4.1 cm) at 45 % of its height, not vertically across its 6.5-7.4 cm
    height (the lower finger then met the floor it stands on); with a centimetre to spare on
    each side of the Piper's 70 mm opening."""
    import numpy as np

    from roboseek_ms.agents.piper import Piper
    from roboseek_ms.reconstruct.objects import make_object

    spec = make_object("onigiri", seed)
    kp = spec.keypoints["grasp"]
    R = quat_to_matrix(torch.tensor([kp["orientation"]], dtype=torch.float64))[0].numpy()
    closing, approach = R[:, 1], R[:, 2]
    assert abs(closing[2]) < 1e-9 and abs(approach[2]) < 1e-9, "level closing, level approach against its face"
    mesh = spec.links[0].parts[0]
    at = np.asarray(kp["position"], float)
    width = _chord(mesh, at, closing)
    stroke = 2 * Piper.gripper_open
    assert 0.035 < width < stroke - 0.02, (width, stroke)
    assert _chord(mesh, at, approach) < stroke - 0.02  # its thickness, along the fingers
    height = float(mesh.vertices[:, 2].max() - mesh.vertices[:, 2].min())
    assert height > stroke - 0.01, "closing vertically would not have fitted: the fix is needed"


def scripted_solution(env, seed: int) -> dict:
    """PRIVILEGED (tests only, never a method): the executor under the boundary with the env's
    ground-truth keypoints for the perceived steps and the task's nominal offsets for the derived
    ones, the IK reacher. Returns the judge's verdicts."""
    doors = {}
    u = env.unwrapped
    u, judged, out, info = run_scripted(env, seed, derived="nominal",
                                        after=lambda st: doors.__setitem__(st.name, round(float(u.door_angle[0]), 3)))
    return {"success": bool(info["success"][0]), "steps": judged, "door": doors}


def fresh_scripted_solution(seed: int) -> dict:
    return in_fresh_env(make, scripted_solution, seed)


def test_the_front_across_rule_closes_level_and_pitches_about_the_closing_axis():
    """The perception rule of the vertical handle and the upright onigiri: the approach against
    the normal of the surface that faces the base, the fingers closing level, the approach
    pitched ``tilt`` down about them; the same orientation as the library's FRONT_QUAT_Y pitched."""
    import numpy as np

    from roboseek_ms.perception.geometry import front_across_quat
    from roboseek_ms.tasks.piper.microwave_placing import _turn_about_y

    rng = np.random.default_rng(0)
    # a door face at x = 0.4 facing the base (-x), points in y-z
    pts = np.stack([np.full(400, 0.4) + rng.normal(0, 1e-4, 400), rng.uniform(-0.1, 0.1, 400), rng.uniform(0.05, 0.25, 400)], -1)
    at = np.array([0.4, 0.0, 0.15])
    for tilt in (0.0, 0.5, 1.0):
        q = front_across_quat(pts, at, np.zeros(3), tilt=tilt)
        R = quat_to_matrix(torch.tensor([q], dtype=torch.float64))[0].numpy()
        assert abs(R[2, 1]) < 1e-6, "closing level"
        np.testing.assert_allclose(R[:, 2], [np.cos(tilt), 0.0, -np.sin(tilt)], atol=1e-3)
        lib = _turn_about_y(np.array([np.sqrt(0.5), 0.0, np.sqrt(0.5), 0.0]), tilt)
        assert abs(float(np.dot(lib, q))) > 0.999


def test_scripted_solution_opens_the_door_and_places_the_onigiri_on_seed_0():
    """One seed of the privileged scripted solution in the fast suite (about 10-20 s): every
    step's predicate holds where it ends, the door pulled past PULL_ENOUGH, then pushed open."""
    r = fresh_scripted_solution(0)
    assert r["success"] and all(r["steps"].values()), r
    assert PULL_ENOUGH < r["door"]["open_door"] < DOOR_OPEN < r["door"]["push_door"], r


@pytest.mark.seeds20
@pytest.mark.slow
def test_scripted_solution_succeeds_on_19_of_20_seeds():
    """The privileged scripted solution over seeds 0-19 (library world, the IK reacher, an env per
    seed; about 10 s an episode on a shared 2-core CPU): 20 of 20 measured (docs/tasks.md)."""
    results = {seed: fresh_scripted_solution(seed) for seed in range(20)}
    failed = {s: r for s, r in results.items() if not r["success"]}
    assert len(failed) <= 1, failed


def test_a_pull_keypoint_moved_along_the_arc_turns_the_hand_with_it_and_the_push_finds_the_hinge():
    """CEM refines open_door's position only. Moved further along the door's arc, the pull's
    orientation must turn with it (:func:`pull_quat`): the push reads the hinge off the two records'
    positions and the turn between their orientations, and a pull 6 cm along the arc with the
    nominal turn put that hinge far off (measured: push_door 0/10 in proxy-real, 6/10 with the
    nominal pull, seeds 20000-20009)."""
    from roboseek_ms.execute.runner import StepRecord
    from roboseek_ms.tasks.piper.microwave_placing import (_handle_quat, _plan_hinge, _turn, door_from_records,
                                                           heading_turn, nominal_pull_offset, pull_quat)
    from roboseek_ms.utils.geometry import quat_mul, yaw_quat

    # the handle grasp in the world: the plan's frame turned by a yaw and moved
    yaw, at = 0.4, torch.tensor([[0.35, -0.2, 0.15]], dtype=torch.float64)
    Y = yaw_quat(torch.tensor([yaw], dtype=torch.float64))
    g_q = quat_mul(Y, _handle_quat())
    R_g = quat_to_matrix(g_q)
    hinge = at[0] + quat_to_matrix(Y)[0] @ _plan_hinge()
    (op, oq) = nominal_pull_offset()
    nominal_p = at + (R_g @ torch.tensor(op, dtype=torch.float64)[:, None])[..., 0]
    nominal_q = quat_mul(g_q, torch.tensor([oq], dtype=torch.float64))
    # at the nominal offset the orientation is the offset's own
    q = pull_quat(nominal_p, nominal_q, at, g_q)
    assert torch.allclose(q.abs(), nominal_q.abs(), atol=1e-9) and float((q * nominal_q).sum().abs()) > 1 - 1e-9
    # 0.2 rad further along the arc about the plan's hinge: the hand turns 0.2 rad more
    for extra in (0.2, -0.3):
        R = quat_to_matrix(Y)[0] @ _turn(PULL_TARGET + extra) @ quat_to_matrix(Y)[0].T
        moved = hinge + R @ (at[0] - hinge)
        q = pull_quat(moved[None], nominal_q, at, g_q)
        # (the door opens about -z: the hand's heading turns by minus the door's angle)
        assert abs(float(heading_turn(nominal_q, q)[0]) + extra) < 1e-6
        assert abs(float(heading_turn(g_q, q)[0]) + PULL_TARGET + extra) < 1e-6
        # and the push's hinge from the two records is the plan's
        rec = lambda p, qq: StepRecord("x", p, qq, p, qq, torch.ones(1, dtype=torch.bool))
        door = door_from_records({"grasp_handle": rec(at, g_q), "open_door": rec(moved[None], q)}, moved[None])
        assert torch.linalg.norm(door["hinge"][0, :2] - hinge[:2]) < 1e-6
        # with the nominal turn kept, the hinge it reads is centimetres off
        bad = door_from_records({"grasp_handle": rec(at, g_q), "open_door": rec(moved[None], nominal_q)}, moved[None])
        assert torch.linalg.norm(bad["hinge"][0, :2] - hinge[:2]) > 0.03

"""RoboSeek-PourFood-v1 (Gen3): the library's pan grasp (the fix the grasp-slip measurement asked
for), the layout's reach search, the four steps, the tool point, the predicates on scripted states
(poured 0 % / 100 %, spilled, the lid on / off, the pan dropped), the food in the state dict, and a
scripted solution through the executor (privileged: ground-truth keypoints and the ground-truth
tool point, a test of the task, never a method). The ManiSkill checks of every registered id are
in tests/test_task_registry.py."""

import math

import gymnasium as gym
import numpy as np
import pytest
import sapien
import torch

import roboseek_ms  # noqa: F401
from roboseek_ms.execute.runner import StepRecord
from roboseek_ms.reconstruct.objects import make_object
from roboseek_ms.tasks.kinova_gen3.pour_food import (ENV_ID, LID_CLEAR, ON_PLATE, TOOL_REACH, lift_transition,
                                                     pour_geometry, pour_motion)
from roboseek_ms.tasks.motion import APPROACH_BACKOFF, RELEASE_HEIGHT
from roboseek_ms.tasks.steps import step_keypoint_pose
from roboseek_ms.utils.geometry import quat_to_matrix

from reach_search import best_ik, in_fresh_env, run_scripted  # noqa: E402

STEPS = ["grasp_lid", "remove_lid", "grasp_pan", "pour_food"]
HAND = ("end_effector_link", "robotiq_arg2f_base_link", "tcp", "left_inner_finger", "right_inner_finger")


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


@pytest.mark.parametrize("seed", range(20))
def test_the_pan_grasp_closes_across_the_handles_root_and_the_wall_flares(seed):
    """The library fixes the grasp-slip measurement asked for (docs/tasks.md, Pour Food): the pan's
    ``handle`` is a top-down grasp (approach straight down, the fingers closing level across the
    handle), on the handle's 20 mm neck (well inside the 2F-85's 85 mm stroke), with the pads'
    edges (11 mm either side of the TCP along the handle) 0.5-4 mm short of the rim: at 60 % along
    the handle (the library's grasp before) the pan turned in the fingers and was dropped in the
    pour. And the wall leans out (a frying pan's flared sides), so that the pieces roll off it
    once the pan is tipped past about 65 degrees."""
    from roboseek_ms.agents.facts import ROBOTIQ_2F85_PAD_SIZE, ROBOTIQ_2F85_STROKE

    spec = make_object("pan", seed)
    kp = spec.keypoints["handle"]
    R = quat_to_matrix(torch.tensor([kp["orientation"]], dtype=torch.float64))[0]
    closing, approach = R[:, 1], R[:, 2]
    assert abs(float(closing[2])) < 1e-9 and abs(float(closing[0])) < 1e-9, f"seed {seed}: closes along {closing}"
    assert float(approach[2]) == pytest.approx(-1.0), f"seed {seed}: the approach {approach.tolist()} is not down"
    x, _, z = kp["position"]
    r = spec.keypoints["rim"]["position"][0]
    # the handle's part around the TCP (the wall's parts reach no further out than the rim)
    at = np.concatenate([m.vertices for m in spec.links[0].parts
                         if m.vertices[:, 0].min() < -r - 0.005 and m.vertices[:, 0].min() <= x <= m.vertices[:, 0].max()])
    width, thick = float(np.ptp(at[:, 1])), float(np.ptp(at[:, 2]))
    assert 0.015 < width < ROBOTIQ_2F85_STROKE - 0.03, f"seed {seed}: the handle is {width * 1e3:.1f} mm across"
    assert at[:, 2].min() < z < at[:, 2].max(), f"seed {seed}: the TCP is not in the handle's height ({thick})"
    pad_w, pad_t, _ = ROBOTIQ_2F85_PAD_SIZE
    # the wall's outer face beside the pads: the 16-segment ring's vertex at -x, its chords either side
    s = np.linspace(width / 2, width / 2 + pad_t, 5)
    wall = -r + s * math.tan(math.pi / 16)
    gap = wall - (x + pad_w / 2)
    assert 0.0005 < gap.min() and gap.max() < 0.004, f"seed {seed}: the pads end {gap * 1e3} mm short of the wall"
    bottom = max(float(np.linalg.norm(m.vertices[:, :2], axis=1).max()) for m in spec.links[0].parts
                 if m.vertices[:, 2].max() < 0.01)
    assert bottom < r - 0.015, f"seed {seed}: the bottom is {bottom:.3f} m across the rim's {r:.3f}: no flare"


# ------------------------------------------------------------------ the layout
def true_grasp_record(u) -> StepRecord:
    """grasp_pan's record as if the hand had closed exactly at the ground-truth keypoint, with the
    ground-truth lip as its tool point (privileged: the layout search and scripted states only)."""
    gp, gq = step_keypoint_pose(u, "grasp_pan")
    lip, _ = u.keypoint_pose("pan", "lip")
    off = (quat_to_matrix(gq).transpose(-1, -2) @ (lip - gp)[..., None])[..., 0]
    return StepRecord("grasp_pan", gp, gq, gp, gq, torch.ones(len(gp), dtype=torch.bool), tool_offset=off)


def reach_rows(env, seeds=range(6)) -> list:
    """The reach search the layout was found by, kept as a test: over the placements of ``seeds``,
    IK (six starts) on the knob and its back-off point, the lid's release point and the point
    above it, the handle and its back-off point, the lift's pieces, and every pose of the pour (the
    turn toward the plate, level over the plate, the tip's pieces, back). Returns rows (seed,
    point, position error m, rotation error rad, arm links under the table top or, for the
    pour, within 2 cm of the plate's rim height over the plate)."""
    u = env.unwrapped
    poses, where = [], []
    for seed in seeds:
        env.reset(seed=seed)
        kp, kq = step_keypoint_pose(u, "grasp_lid")
        pts = [("knob back-off", kp[0] - APPROACH_BACKOFF * quat_to_matrix(kq)[0, :, 2], kq[0]), ("knob", kp[0], kq[0])]
        rp, rq = step_keypoint_pose(u, "remove_lid")
        pts += [("release above", rp[0] + torch.tensor([0.0, 0.0, RELEASE_HEIGHT]), rq[0]), ("release", rp[0], rq[0])]
        gp, gq = step_keypoint_pose(u, "grasp_pan")
        pts += [("handle back-off", gp[0] - APPROACH_BACKOFF * quat_to_matrix(gq)[0, :, 2], gq[0]), ("handle", gp[0], gq[0])]
        lift = [w for w in lift_transition(None, gp, gq, None, None, {}) if not w.hold]
        pts += [(f"lift {i}", w.pos[0], w.quat[0]) for i, w in enumerate(lift)]
        top = lift[-1].pos
        ip, iq = step_keypoint_pose(u, "pour_food")
        for i, w in enumerate(pour_motion(ip, iq, {"grasp_pan": true_grasp_record(u)})):
            if not w.hold:
                pts.append((f"pour {i}", (top + w.pos)[0] if w.relative else w.pos[0], w.quat[0]))
        poses += [(p, q) for _, p, q in pts]
        plate = u.plate_pose().p[0].double()
        where += [(seed, name, plate, u.plate_radius) for name, _, _ in pts]
    model, q, pe, re = best_ik("kinova_gen3", poses)
    links = model.chain.forward(q, all_links=True)
    rows = []
    for i, (seed, point, plate, rp) in enumerate(where):
        hit = []
        for name, T in links.items():
            if name in HAND or name == model.chain.root:
                continue
            p = T[i, :3, 3]
            over_plate = float(torch.linalg.norm(p[:2] - plate[:2])) < rp and float(p[2]) < 0.04
            if float(p[2]) < 0.0 or (point.startswith("pour") and over_plate):
                hit.append(name)
        rows.append((seed, point, float(pe[i]), float(re[i]), hit))
    return rows


@pytest.fixture(scope="module")
def reach_search(env):
    return reach_rows(env)


def _misses(rows, points):
    return [(s, n, round(pe * 1e3, 1), round(re, 3), hit) for s, n, pe, re, hit in rows
            if n.split(" ")[0] in points and not (pe < 0.005 and re < 0.05 and not hit)]


def test_layout_the_gen3_reaches_the_lid_the_handle_the_lift_and_the_whole_pour(reach_search):
    points = ("knob", "release", "handle", "lift", "pour")
    assert not _misses(reach_search, points), _misses(reach_search, points)


# ------------------------------------------------------------------ the task
def test_both_worlds_build_reset_and_expose_the_four_steps(env):
    real = make("proxy-real")
    try:
        for e in (env, real):
            u = e.unwrapped
            assert u.step_names == STEPS
            assert u.step_by_name("pour_food").tool == ("pan", "lip")
            assert u.step_by_name("remove_lid").frame == "grasp_lid"
            obs, info = e.reset(seed=0)
            assert set(obs["extra"]) >= {"tcp_pose", "pan_pose", "lid_pose", "plate_pose", "food_on_plate"}
            assert not bool(info["success"][0]) and float(info["food_in_pan"][0]) == 1.0
            assert not bool(info["lid_off"][0])
            # the lid sits on the pan, centred
            lid, pan = u.lid_centre()[0], u.pan_pose().p[0]
            assert float(torch.linalg.norm((lid - pan)[:2])) < 0.002
            assert float(lid[2] - pan[2]) == pytest.approx(u.pan_height - u.lid_lip, abs=3e-3)
            # the lip: the far rim point, across the pan from the handle
            lip, _ = u.keypoint_pose("pan", "lip")
            hp, _ = u.keypoint_pose("pan", "handle")
            assert float(lip[0, 2]) == pytest.approx(u.pan_height, abs=2e-3)
            assert float(torch.linalg.norm((lip - pan)[0, :2])) == pytest.approx(u.pan_radius, abs=1e-4)
            assert float(torch.linalg.norm((lip - hp)[0, :2])) > 2 * u.pan_radius
            # the handle toward the robot, the lid's rest spot clear of the pan
            assert float(hp[0, 0]) < float(pan[0]) - u.pan_radius
            rp, _ = u.keypoint_pose("pan_lid", "lid_rest")
            assert float(torch.linalg.norm((rp - pan)[0, :2])) >= u.pan_radius + LID_CLEAR
        phys = real.unwrapped.world_params["physics"]
        assert set(phys) >= {"friction_scale", "mass_scale", "food_friction_scale", "food_mass_scale"}
        assert 0.8 <= phys["food_friction_scale"][0] <= 1.2
    finally:
        real.close()


def test_predicates_on_scripted_states(env):
    """Poured 0 % (at reset, the lid on), 100 % on the plate with the lid on the pan (no success),
    then with the lid set aside (success), three quarters on the plate and the rest on the table
    (spilled, no success), and the pan knocked over, not held (dropped)."""
    u = env.unwrapped
    env.reset(seed=3)
    info = u.get_info()
    assert float(info["food_on_plate"][0]) == 0.0 and float(info["food_spilled"][0]) == 0.0
    assert not bool(info["step_success/pour_food"][0]) and not bool(info["success"][0])
    assert not bool(info["step_success/remove_lid"][0])
    plate = u.plate_pose().p[0]
    on_plate = u.food.layout(plate[:2].tolist(), u.plate_radius * 0.6, float(plate[2]) + 0.008, seed=0)
    u.food.set_positions(on_plate[None])
    for _ in range(10):
        env.step(hold(env))
    info = u.get_info()
    assert float(info["food_on_plate"][0]) == 1.0 and float(info["food_spilled"][0]) == 0.0
    assert bool(info["step_success/pour_food"][0]) and not bool(info["lid_off"][0]) and not bool(info["success"][0])
    # the lid set down beside the pan, at rest
    rp, _ = u.keypoint_pose("pan_lid", "lid_rest")
    lp = u.lid.pose.p[0].tolist()
    u.lid.set_pose(sapien.Pose([float(rp[0, 0]), float(rp[0, 1]), 0.001], u.lid.pose.q[0].tolist()))
    u.lid.set_linear_velocity(torch.zeros(1, 3))
    for _ in range(10):
        env.step(hold(env))
    info = u.get_info()
    assert bool(info["lid_off"][0]) and bool(info["step_success/remove_lid"][0]) and bool(info["success"][0]), lp
    # a quarter of it on the table behind the pan
    pos = u.food.positions().clone()
    pos[0, :6, 0] = 0.25 + 0.016 * torch.arange(6)
    pos[0, :6, 1] = 0.3
    pos[0, :6, 2] = 0.007
    u.food.set_positions(pos)
    info = u.get_info()
    assert float(info["food_on_plate"][0]) == pytest.approx(19 / 25) and float(info["food_spilled"][0]) == pytest.approx(6 / 25)
    assert not bool(info["step_success/pour_food"][0]) and not bool(info["success"][0])
    # all back on the plate, the pan on its side, not held: dropped
    u.food.set_positions(torch.as_tensor(on_plate, dtype=torch.float32)[None])
    c = u.pan.pose.p[0].tolist()
    u.pan.set_pose(sapien.Pose([c[0], c[1], 0.13], [0.7071068, 0.7071068, 0.0, 0.0]))
    info = u.get_info()
    assert float(info["food_on_plate"][0]) == 1.0 and not bool(info["pan_not_dropped"][0])
    assert not bool(info["success"][0])


def test_the_food_is_in_the_state_dict(env):
    u = env.unwrapped
    env.reset(seed=4)
    state = u.get_state_dict()
    assert {f"food_{i}" for i in range(25)} <= set(state["actors"])
    before = u.food.positions().clone()
    u.food.set_positions(before + torch.tensor([0.0, 0.0, 0.2]))
    assert not torch.allclose(u.food.positions(), before)
    u.set_state_dict(state)
    torch.testing.assert_close(u.food.positions(), before)


def test_the_pour_falls_back_on_the_nominal_lip_for_a_far_tool_point(env):
    """A perceived tool point further than TOOL_REACH from the TCP is not on the held pan: the pour
    turns about the nominal lip's pivot, which lies near the true one."""
    u = env.unwrapped
    env.reset(seed=5)
    rec = true_grasp_record(u)
    ip, _ = step_keypoint_pose(u, "pour_food")
    far = rec.tool_offset * (TOOL_REACH + 0.1) / torch.linalg.norm(rec.tool_offset, dim=-1, keepdim=True)
    base = dict(keypoint_pos=rec.keypoint_pos, keypoint_quat=rec.keypoint_quat, tcp_pos=rec.tcp_pos,
                tcp_quat=rec.tcp_quat, held=rec.held)
    nominal = pour_geometry(ip, {"grasp_pan": StepRecord("grasp_pan", **base)})
    measured = pour_geometry(ip, {"grasp_pan": StepRecord("grasp_pan", **base, tool_offset=far)})
    torch.testing.assert_close(measured[1], nominal[1])
    truth = pour_geometry(ip, {"grasp_pan": rec})
    assert float(torch.linalg.norm(truth[1] - nominal[1])) < 0.02, "the nominal lip is near the true one"
    # the hand turns the pan's heading across the line from the robot's base to the plate
    x1 = quat_to_matrix(truth[2])[0, :2, 0]
    radial = ip[0, :2] / ip[0, :2].norm()
    assert abs(float((x1 / x1.norm() * radial).sum())) < 1e-3
    assert float(radial[0] * x1[1] - radial[1] * x1[0]) > 0, "counter-clockwise"


# ------------------------------------------------------------------ the scripted solution
def scripted_solution(env, seed: int) -> dict:
    """PRIVILEGED (tests only, never a method): the executor under the boundary with the env's
    ground-truth keypoints and the ground-truth lip as the tool point, the IK reacher. Returns the
    judge's verdicts."""
    u, judged, out, info = run_scripted(env, seed)
    return {"success": bool(info["success"][0]), "steps": judged, "on_plate": float(info["food_on_plate"][0]),
            "spilled": float(info["food_spilled"][0]), "lid_off": bool(info["lid_off"][0]),
            "tool": out["memory"]["grasp_pan"].tool_offset, "control_steps": int(u.elapsed_steps[0])}


def fresh_scripted_solution(seed: int) -> dict:
    return in_fresh_env(make, scripted_solution, seed)


def test_scripted_solution_pours_on_one_seed():
    """Seed 1 (library world, the IK reacher): the lid lifted off and set aside, the pan grasped at
    its handle's root, the far rim measured in the hand (across the pan along the handle), the food
    poured onto the plate."""
    r = fresh_scripted_solution(1)
    tool = r["tool"][0]
    assert 0.22 < float(tool[0]) < 0.30, "the lip along the handle (the TCP's x), across the pan"
    assert abs(float(tool[1])) < 0.02 and abs(float(tool[2])) < 0.03
    assert r["steps"] == {s: True for s in STEPS}, r
    assert r["success"] and r["on_plate"] >= ON_PLATE and r["lid_off"], r


@pytest.mark.seeds20
@pytest.mark.slow
def test_scripted_solution_succeeds_on_19_of_20_seeds():
    """The privileged scripted solution over seeds 0-19 (library world): goal 95 %. Measured: 20 of
    20 (96-100 % on the plate), 160-298 s for the 20 on a shared 2-core CPU."""
    results = {seed: fresh_scripted_solution(seed) for seed in range(20)}
    failed = {s: {k: v for k, v in r.items() if k != "tool"} for s, r in results.items() if not r["success"]}
    assert len(failed) <= 1, failed

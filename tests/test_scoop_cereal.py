"""RoboSeek-ScoopCereal-v1 (Gen3): the layout's reach search, the spoon's load and the scoop and
dump motions (pure), the predicates on scripted states (nothing in the spoon / a full spoon, all in
the target bowl, spilled), both worlds, and a scripted solution through the executor
(privileged: ground-truth keypoints and the ground-truth spoon bowl as the tool point, a test of
the task, never a method). The ManiSkill checks of every registered id are in
tests/test_task_registry.py; the spoon's library fix is pinned in tests/test_assets.py."""

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

import roboseek_ms  # noqa: F401
from roboseek_ms.execute.runner import StepRecord
from roboseek_ms.tasks.kinova_gen3.scoop_cereal import (DIP, DRAG, DUMP_ABOVE, DUMP_ROLL, ENV_ID, IN_TARGET, INSIDE_OVER_FLOOR,
                                                        LEVEL_TO, LIFT_TILT, MAX_DEPENETRATION, SCOOP_LIFT,
                                                        SPOON_CONTACT_OFFSET, SPOON_TIP, TIP_OVER_FLOOR,
                                                        dump_motion, flared_layout, grasp_motion, lift_transition,
                                                        scoop_motion)
from roboseek_ms.tasks.motion import CLOSED, pitched, tcp_for_tool
from roboseek_ms.tasks.predicates import count, points_in_spoon
from roboseek_ms.tasks.steps import step_keypoint_pose
from roboseek_ms.utils.geometry import quat_to_matrix

from reach_search import best_ik, in_fresh_env, run_scripted  # noqa: E402

STEPS = ["grasp_spoon", "scoop", "dump"]
HAND = ("end_effector_link", "robotiq_arg2f_base_link", "tcp")  # over a bowl while the spoon works in it
PAD_HALF = 0.019  # m: the 2F-85's pads reach this far below the TCP along its approach


def make(world="library", **kw):
    return gym.make(ENV_ID, robot_uids="kinova_gen3", obs_mode="state_dict", world=world, sim_backend="physx_cpu", **kw)


@pytest.fixture(scope="module")
def env():
    e = make()
    yield e
    e.close()


# ------------------------------------------------------------------ pure pieces
def test_points_in_spoon_counts_the_pieces_in_the_bowls_ellipse_and_height_band():
    """A spoon frame turned 90 degrees about z at (0.5, 0, 0.1): its bowl's ellipse (3 x 2 cm about
    x = 6 cm) lies along the world's y. Points: the middle (in), 2.5 cm along the spoon (in), 2.5 cm
    across it (out: the half-width is 2 cm), under its bottom (out), over its band (out)."""
    q = torch.tensor([[math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)]])
    p = torch.tensor([[0.5, 0.0, 0.1]])
    pts = torch.tensor([[[0.5, 0.06, 0.105], [0.5, 0.085, 0.105], [0.475, 0.06, 0.105], [0.5, 0.06, 0.097],
                         [0.5, 0.06, 0.125]]])
    m = points_in_spoon(pts, p, q, (0.06, 0.0, 0.0), (0.03, 0.02), -0.002, 0.02)
    assert m.tolist() == [[True, True, False, False, False]]
    assert count(m).tolist() == [2]
    assert count(torch.zeros(2, 0, dtype=torch.bool)).tolist() == [0, 0]


def test_tcp_for_tool_and_pitched_tip_the_held_tools_point_down_along_the_heading():
    heading = torch.tensor([[1.0, 0.0, 0.0]])
    down = torch.tensor([[0.0, 1.0, 0.0, 0.0]])  # pointing down, the TCP's x along the world's
    q = pitched(down, heading, math.radians(30))
    x = quat_to_matrix(q)[0, :, 0]
    assert float(x[2]) == pytest.approx(-0.5, abs=1e-6) and float(x[0]) == pytest.approx(math.sqrt(3) / 2, abs=1e-6)
    tool = torch.tensor([[0.09, 0.0, 0.02]])
    tcp = tcp_for_tool(torch.tensor([[0.5, 0.0, 0.1]]), tool, q)
    back = tcp + (quat_to_matrix(q) @ tool[..., None])[..., 0]
    torch.testing.assert_close(back, torch.tensor([[0.5, 0.0, 0.1]]))


def _record(tool, tcp=(0.35, -0.3, 0.027)):
    p = torch.tensor([tcp])
    q = torch.tensor([[0.0, 1.0, 0.0, 0.0]])
    return StepRecord("grasp_spoon", p, q, p, q, torch.ones(1, dtype=torch.bool), tool_offset=torch.tensor([tool]))


def _tool_path(w, tool):
    """[n, 3] tool points and [n] tip-down angles (rad) of waypoints ``w`` holding ``tool``."""
    t = torch.tensor([tool])
    pts = torch.stack([(x.pos + (quat_to_matrix(x.quat) @ t[..., None])[..., 0])[0] for x in w])
    ang = torch.stack([-torch.asin(quat_to_matrix(x.quat)[0, 2, 0]) for x in w])
    return pts, ang


def test_the_scoop_enters_tip_down_drags_levelling_over_the_floor_and_lifts_tipped_up():
    """For the perceived middle of the cereal bowl at (0.5, -0.12), 3 cm up: the spoon's point
    enters 3.5 cm short of it toward the robot tipped 45 degrees down, its tip ``TIP_OVER_FLOOR``
    over the floor the task expects; drags 6.5 cm along the heading, levelling to 25 degrees with
    its tip 4 mm over the floor; lifts 12 cm, ending tipped 10 degrees up; every waypoint closed,
    the drag in pieces of at most 1 cm."""
    tool = (0.09, 0.0, 0.0225)
    inside = torch.tensor([[0.5, -0.12, 0.03]])
    w = scoop_motion(inside, torch.tensor([[0.0, 1.0, 0.0, 0.0]]), {"grasp_spoon": _record(tool)})
    assert all(x.gripper == CLOSED for x in w)
    pts, ang = _tool_path([x for x in w if not x.hold], tool)
    heading = inside[0, :2] / torch.linalg.norm(inside[0, :2])
    floor = 0.03 - INSIDE_OVER_FLOOR

    def tip(i):
        return float(pts[i, 2]) - SPOON_TIP[0] * math.sin(float(ang[i])) - SPOON_TIP[1] * math.cos(float(ang[i]))

    entry = 4  # over the entry, then down in four pieces
    assert float(ang[0]) == pytest.approx(DIP, abs=1e-4) and float(ang[entry]) == pytest.approx(DIP, abs=1e-4)
    torch.testing.assert_close(pts[entry, :2], inside[0, :2] - 0.035 * heading, atol=1e-5, rtol=0)
    assert tip(entry) - floor == pytest.approx(TIP_OVER_FLOOR[0], abs=1e-4)
    end = entry + 8
    assert float(ang[end]) == pytest.approx(LEVEL_TO, abs=1e-4)
    assert tip(end) - floor == pytest.approx(TIP_OVER_FLOOR[1], abs=1e-4)
    assert float(torch.linalg.norm(pts[end, :2] - pts[entry, :2])) == pytest.approx(DRAG, abs=1e-5)
    steps = torch.linalg.norm(pts[entry + 1:end + 1] - pts[entry:end], dim=-1)
    assert float(steps.max()) <= 0.01
    assert min(tip(i) for i in range(entry, end + 1)) >= floor + TIP_OVER_FLOOR[1] - 1e-4, "the tip stays off the floor"
    assert float(ang[-1]) == pytest.approx(LIFT_TILT, abs=1e-4)
    assert float(pts[-1, 2] - pts[end, 2]) == pytest.approx(SCOOP_LIFT, abs=1e-5)
    with pytest.raises(KeyError, match="grasp_spoon"):
        scoop_motion(inside, torch.tensor([[0.0, 1.0, 0.0, 0.0]]), {})


def test_the_dump_rolls_the_spoon_about_its_point_over_the_target_bowl():
    """The spoon's point stays ``DUMP_ABOVE`` over the perceived inside of the target bowl while the
    spoon rolls about its own axis to ``DUMP_ROLL`` and back; a tool point measured off the spoon,
    or over its grip, falls back on the nominal one."""
    tool = (0.09, 0.0, 0.0225)
    inside = torch.tensor([[0.5, 0.15, 0.03]])
    mem = {"grasp_spoon": _record(tool)}
    w = [x for x in dump_motion(inside, torch.tensor([[0.0, 1.0, 0.0, 0.0]]), mem) if not x.hold]
    pts, _ = _tool_path(w, tool)
    over = inside[0] + torch.tensor([0.0, 0.0, DUMP_ABOVE])
    torch.testing.assert_close(pts[1:-1], over.expand(len(pts) - 2, 3), atol=1e-5, rtol=0)
    assert float(pts[0, 2]) > float(over[2]) + 0.04 and float(pts[-1, 2]) > float(over[2]) + 0.04
    rolls = [float(torch.acos((quat_to_matrix(x.quat)[0, :, 1] @ quat_to_matrix(w[1].quat)[0, :, 1]).clamp(-1, 1)))
             for x in w]
    assert max(rolls) == pytest.approx(DUMP_ROLL, abs=1e-3)
    near = {"grasp_spoon": _record((0.0, 0.0, -0.003))}  # a registered reconstruction's ``top``, over the grip
    far = {"grasp_spoon": _record((0.0, 0.3, 0.0))}
    nominal = {"grasp_spoon": StepRecord("grasp_spoon", *([torch.zeros(1, 3), torch.tensor([[0.0, 1.0, 0.0, 0.0]])] * 2),
                                         torch.ones(1, dtype=torch.bool))}
    torch.testing.assert_close(dump_motion(inside, inside, far)[0].pos, dump_motion(inside, inside, nominal)[0].pos)
    torch.testing.assert_close(dump_motion(inside, inside, near)[0].pos, dump_motion(inside, inside, nominal)[0].pos)


def test_flared_layout_fills_the_bowl_in_layers_inside_its_wall_and_refuses_a_fill_too_big():
    foot = (0.5, -0.1, 0.001)
    rim, h, r = 0.088, 0.052, 0.0045
    pos = flared_layout(150, foot, 0.008, rim, h, r, seed=3)
    assert pos.shape == (150, 3)
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1) + np.eye(150)
    assert d.min() >= 2 * r, "no two pieces overlap"
    rad = np.linalg.norm(pos[:, :2] - np.asarray(foot[:2]), axis=1)
    z = pos[:, 2] - foot[2]
    wall = (0.5 + 0.5 * (z - r - 0.008) / (h - 0.008)) * rim * math.cos(math.pi / 12) - 0.004
    assert (rad + r < wall).all(), "every piece inside the wall at its lowest point"
    assert z.min() >= 0.008 + r - 1e-9 and z.max() < h
    with pytest.raises(ValueError, match="do not fit"):
        flared_layout(5000, foot, 0.008, rim, h, r)


# ------------------------------------------------------------------ the layout
def true_grasp_record(u) -> StepRecord:
    """grasp_spoon's record as if the hand had closed exactly at the ground-truth keypoint, with the
    ground-truth spoon bowl point as its tool point (privileged: the layout search and scripted
    states only)."""
    gp, gq = step_keypoint_pose(u, "grasp_spoon")
    sp, _ = u.keypoint_pose("spoon", "scoop")
    off = (quat_to_matrix(gq).transpose(-1, -2) @ (sp - gp)[..., None])[..., 0]
    return StepRecord("grasp_spoon", gp, gq, gp, gq, torch.ones(len(gp), dtype=torch.bool), tool_offset=off)


def reach_rows(env, seeds=range(4)) -> list:
    """The reach search the layout was found by, kept as a test: over the placements of ``seeds``,
    IK (six starts) on every pose of the spoon's grasp (over it, the back-off point, in), the lift,
    the scoop (over the entry, down, every piece of the drag, the lift) and the dump (the carry,
    every piece of the roll and back). Returns rows (seed, point, position error m, rotation error
    rad, what it hits: arm links within 2 cm of either bowl's cylinder or under the table, and
    "pads" where the pads' lower end comes within 1 cm of a bowl's wall below its rim)."""
    u = env.unwrapped
    poses, where = [], []
    for seed in seeds:
        env.reset(seed=seed)
        mem = {"grasp_spoon": true_grasp_record(u)}
        gp, gq = step_keypoint_pose(u, "grasp_spoon")
        pts = [(f"grasp {i}", w.pos[0], w.quat[0]) for i, w in enumerate(grasp_motion(gp, gq, {})) if not w.hold]
        pts += [(f"lift {i}", w.pos[0], w.quat[0]) for i, w in enumerate(lift_transition(None, gp, gq, None, None, {}))
                if not w.hold]
        ip, iq = step_keypoint_pose(u, "scoop")
        ws = scoop_motion(ip, iq, mem)
        pts += [(f"scoop {i}", w.pos[0], w.quat[0]) for i, w in enumerate(ws) if not w.hold]
        mem["scoop"] = StepRecord("scoop", ip, iq, ws[-1].pos, ws[-1].quat, torch.ones(1, dtype=torch.bool))
        dp, dq = step_keypoint_pose(u, "dump")
        pts += [(f"dump {i}", w.pos[0], w.quat[0]) for i, w in enumerate(dump_motion(dp, dq, mem)) if not w.hold]
        poses += [(p, q) for _, p, q in pts]
        bowls = [(u.container_pose(o).p[0].double(), rad, h) for o, rad, h in
                 (("cereal_bowl", u.source_radius, u.source_height), ("bowl", u.target_radius, u.target_height))]
        where += [(seed, name, bowls) for name, _, _ in pts]
    model, q, pe, re = best_ik("kinova_gen3", poses)
    links = model.chain.forward(q, all_links=True)
    rows = []
    for i, (seed, point, bowls) in enumerate(where):
        hit = []
        T = links["tcp"][i]
        pad = T[:3, 3] + PAD_HALF * T[:3, 2]  # the pads' lower end
        for c, rb, hb in bowls:
            d = float(torch.linalg.norm(pad[:2] - c[:2]))
            z = float(pad[2] - c[2])
            inner = (0.5 + 0.5 * min(max(z / hb, 0.0), 1.0)) * rb
            if z < hb and abs(d - inner) < 0.01 + 0.5 * (rb - inner) * (d > inner):
                hit.append("pads")
            for name, L in links.items():
                if name in HAND or name == model.chain.root:
                    continue
                p = L[i, :3, 3]
                if float(torch.linalg.norm(p[:2] - c[:2])) < rb + 0.02 and float(p[2] - c[2]) < hb + 0.02:
                    hit.append(name)
        for name, L in links.items():
            if name != model.chain.root and float(L[i, 2, 3]) < 0.0:
                hit.append(name)
        rows.append((seed, point, float(pe[i]), float(re[i]), hit))
    return rows


def test_layout_the_gen3_reaches_the_spoon_the_scoop_and_the_dump_clear_of_both_bowls(env):
    rows = reach_rows(env)
    misses = [(s, n, round(pe * 1e3, 1), round(re, 3), hit) for s, n, pe, re, hit in rows
              if not (pe < 0.005 and re < 0.05 and not hit)]
    assert not misses, misses
    assert sum(n.startswith("scoop") for _, n, *_ in rows) >= 4 * 18, "every piece of the scoop was searched"
    assert sum(n.startswith("dump") for _, n, *_ in rows) >= 4 * 26, "every piece of the roll was searched"


# ------------------------------------------------------------------ the env
def test_both_worlds_build_reset_and_expose_the_three_steps(env):
    real = make("proxy-real")
    try:
        for e in (env, real):
            u = e.unwrapped
            assert u.step_names == STEPS
            assert u.step_by_name("scoop").tool == ("spoon", "scoop") == u.step_by_name("dump").tool
            obs, info = e.reset(seed=0)
            assert set(obs["extra"]) >= {"tcp_pose", "spoon_pose", "cereal_bowl_pose", "bowl_pose", "in_target"}
            assert not bool(info["success"][0]) and int(info["in_source"][0]) == 150
            assert int(info["in_target"][0]) == 0 and float(info["cereal_spilled"][0]) == 0.0
            gp, gq = u.keypoint_pose("spoon", "grasp")
            R = quat_to_matrix(gq)[0]
            spoon_x = quat_to_matrix(u.spoon.pose.q)[0, :, 0]
            assert float(R[2, 2]) == pytest.approx(-1.0, abs=1e-5), "top-down"
            assert abs(float(R[:, 1] @ spoon_x)) < 1e-5 and abs(float(R[2, 1])) < 1e-5, "closing level, across"
            assert float(gp[0, 2]) > PAD_HALF + 0.005, "the pads clear the table"
            piece, spoon = u.cereal.particles[0]._bodies[0], u.spoon._bodies[0]
            assert piece.get_max_depenetration_velocity() == pytest.approx(MAX_DEPENETRATION)
            assert spoon.get_max_depenetration_velocity() == pytest.approx(MAX_DEPENETRATION)
            assert spoon.collision_shapes[0].get_contact_offset() == pytest.approx(SPOON_CONTACT_OFFSET)
        phys = real.unwrapped.world_params["physics"]
        assert set(phys) >= {"friction_scale", "mass_scale", "cereal_friction_scale", "cereal_mass_scale"}
    finally:
        real.close()
    with pytest.raises(ValueError, match="placement_jitter"):
        make(placement_jitter=(0.1, 0.0))


def test_place_spoon_is_an_opt_in_fourth_step_and_a_bad_value_is_refused():
    import sapien

    e = make(place_spoon=True)
    try:
        u = e.unwrapped
        assert u.step_names == [*STEPS, "place_spoon"]
        step = u.step_by_name("place_spoon")
        assert step.frame == "grasp_spoon" and step.gripper == "release" and not step.perceived
        e.reset(seed=3)
        rest, _ = u.keypoint_pose("spoon", "rest")
        grasp, _ = u.keypoint_pose("spoon", "grasp")
        torch.testing.assert_close(rest, grasp)  # where it lies now is where it lay
        assert not bool(u.evaluate()["step_success/place_spoon"][0]), "lying where it lay is not put back"
        start = u.spoon.pose
        p = start.p[0].tolist()
        u.spoon.set_pose(sapien.Pose([p[0], p[1], p[2] + 0.1], start.q[0].tolist()))
        assert not bool(u.evaluate()["step_success/place_spoon"][0]), "in the air"
        state = u.get_state_dict()  # it was lifted: that comes back with the state
        u.spoon.set_pose(sapien.Pose([p[0] + 0.03, p[1], p[2]], start.q[0].tolist()))
        assert bool(u.evaluate()["step_success/place_spoon"][0]), "lifted, then down 3 cm from where it lay"
        u.spoon.set_pose(sapien.Pose([p[0] + 0.08, p[1], p[2]], start.q[0].tolist()))
        assert not bool(u.evaluate()["step_success/place_spoon"][0]), "8 cm off"
        e.reset(seed=3)
        u.set_state_dict(state)
        u.spoon.set_pose(sapien.Pose([p[0] + 0.03, p[1], p[2]], start.q[0].tolist()))
        assert bool(u.evaluate()["step_success/place_spoon"][0]), "the lift restored with the state"
    finally:
        e.close()
    with pytest.raises(ValueError, match="place_spoon must be True or False"):
        make(place_spoon="yes")


def _teleport(u, pts):
    """Put the cereal (not stepping the physics) at ``pts`` [150, 3]."""
    u.cereal.set_positions(torch.as_tensor(pts, dtype=torch.float32)[None])


def test_the_counts_on_scripted_states(env):
    """At reset the whole fill lies in the cereal bowl, none in the spoon; 16 pieces laid in the
    spoon's bowl count 16 (the rest spilled beside the bowls on the table); then every piece in the
    target bowl: the dump's predicate holds, nothing is spilled, but the task fails with the spoon
    not held; a reset brings the fill back."""
    u = env.unwrapped
    env.reset(seed=1)
    info = u.evaluate()
    assert int(info["in_spoon"][0]) == 0 and not bool(info["step_success/scoop"][0])
    (cx, cy, _), (a, b), _ = u.spoon_bowl
    local = np.array([[cx + a * 0.55 * i, b * 0.55 * j, 0.006] for i in (-1, 0, 1) for j in (-1, 0, 1)]
                     + [[cx + a * 0.3 * i, b * 0.3 * j, 0.016] for i in (-1, 1) for j in (-1, 1)]
                     + [[cx, 0.0, 0.016], [cx + a * 0.6, 0.0, 0.016], [cx - a * 0.6, 0.0, 0.016]])
    T = u.spoon.pose.to_transformation_matrix()[0].double().numpy()
    in_spoon = local @ T[:3, :3].T + T[:3, 3]
    table = np.array([[0.3 + 0.012 * (k % 20), 0.35 + 0.012 * (k // 20), 0.005] for k in range(150 - 16)])
    _teleport(u, np.concatenate([in_spoon, table]))
    info = u.evaluate()
    assert int(info["in_spoon"][0]) == 16 and int(info["in_source"][0]) == 0
    assert float(info["cereal_spilled"][0]) == pytest.approx(134 / 150, abs=1e-6)
    foot = u.container_pose("bowl").p[0].tolist()
    _teleport(u, flared_layout(150, foot, 0.008, u.target_radius, u.target_height + 0.02, 0.0045))
    info = u.evaluate()
    assert int(info["in_target"][0]) == 150 >= IN_TARGET and float(info["cereal_spilled"][0]) == 0.0
    assert bool(info["step_success/dump"][0]) and not bool(info["spoon_held"][0]) and not bool(info["success"][0])
    env.reset(seed=1)
    assert int(u.evaluate()["in_source"][0]) == 150


def test_the_cereal_stays_in_its_bowl_at_rest_and_in_the_state_dict(env):
    """One second of physics with the arm still: no piece leaves the cereal bowl (the layout settles
    by at most its lattice's slack, not a pile that bursts); the fill's poses at reset come back
    with the state dict."""
    u = env.unwrapped
    env.reset(seed=2)
    state = u.get_state_dict()
    laid = u.cereal.positions().clone()
    for _ in range(20):
        env.step(torch.zeros(env.action_space.shape))
    info = u.get_info()
    assert int(info["in_source"][0]) == 150 and float(info["cereal_spilled"][0]) == 0.0
    assert float(u.cereal.velocities().norm(dim=-1).max()) < 0.05
    settled = u.cereal.positions().clone()
    assert float((settled - laid).norm(dim=-1).max()) < 0.03, "settled within a piece's size"
    u.set_state_dict(state)
    torch.testing.assert_close(u.cereal.positions(), laid, atol=1e-5, rtol=0)


def test_the_sim_world_finds_the_bowls_the_spoons_bowl_and_its_point_on_reconstructed_packages(tmp_path):
    """A reconstructed package carries ``top`` and ``center`` only (reconstruct/build.py), no
    ``rim`` and no ``spoon_bowl``: the bowls' rims and floors, the spoon's bowl and its ``scoop``
    point then come from the collision surfaces. Here the library's packages stripped so: the
    rims within 5 mm, the spoon's bowl within 3 mm of the library's, its point within 3 mm, and the
    fill laid out in the cereal bowl stays in it."""
    import json
    import shutil

    from roboseek_ms.tasks.world import library_packages

    packages = {}
    for name, src in library_packages(("spoon", "cereal_bowl", "bowl")).items():
        dst = tmp_path / name
        shutil.copytree(src, dst)
        meta = json.loads((dst / "asset.json").read_text())
        top = max(v["position"][2] for v in meta["keypoints"].values())
        meta["keypoints"] = {"top": {"link": name, "position": [0.0, 0.0, top]},
                             "center": {"link": name, "position": [0.0, 0.0, 0.02]}}
        meta.pop("spoon_bowl", None)
        (dst / "asset.json").write_text(json.dumps(meta))
        packages[name] = dst
    sim = make("sim", packages=packages)
    ref = make()
    try:
        s, r = sim.unwrapped, ref.unwrapped
        assert abs(s.source_radius - r.source_radius) < 0.005 and abs(s.target_radius - r.target_radius) < 0.005
        (sc, sa, _), (rc, ra, _) = s.spoon_bowl, r.spoon_bowl
        assert np.abs(np.subtract(sc, rc)).max() < 0.003 and np.abs(np.subtract(sa, ra)).max() < 0.003, (s.spoon_bowl, r.spoon_bowl)
        sim.reset(seed=2)
        ref.reset(seed=2)
        sp, _ = s.keypoint_pose("spoon", "scoop")
        rp, _ = r.keypoint_pose("spoon", "scoop")
        assert float(torch.linalg.norm(sp - rp)) < 0.003
        for _ in range(10):
            sim.step(torch.zeros(sim.action_space.shape))
        info = s.get_info()
        assert int(info["in_source"][0]) == 150 and float(info["cereal_spilled"][0]) == 0.0
    finally:
        ref.close()
        sim.close()


# ------------------------------------------------------------------ scripted solution
def scripted_solution(env, seed: int) -> dict:
    """PRIVILEGED (tests only, never a method): the executor under the boundary with the env's
    ground-truth keypoints and the ground-truth spoon bowl as the tool point, the IK reacher.
    Returns the judge's verdicts."""
    u, judged, out, info = run_scripted(env, seed)
    return {"success": bool(info["success"][0]), "steps": judged, "in_target": int(info["in_target"][0]),
            "spilled": float(info["cereal_spilled"][0]), "tool": out["memory"]["grasp_spoon"].tool_offset}


def fresh_scripted_solution(seed: int, **kw) -> dict:
    return in_fresh_env(lambda: make(**kw), scripted_solution, seed)


def test_scripted_solution_scoops_cereal_into_the_bowl_and_puts_the_spoon_back_on_one_seed():
    """Seed 0 (library world, the IK reacher), with the optional fourth step: the spoon grasped,
    its bowl measured in the hand (ahead along the TCP's x and below it), the scoop lifts pieces
    out of the cereal bowl, the dump puts at least ``IN_TARGET`` into the target bowl, little
    spilled, the spoon let go where it lay (place_spoon, derived in the grasp's end TCP frame). The
    three-step task's seeds run in the 20-seed test."""
    r = fresh_scripted_solution(0, place_spoon=True)
    tool = r["tool"][0]
    assert 0.07 < float(tool[0]) < 0.11 and 0.015 < float(tool[2]) < 0.035, tool
    assert r["steps"] == {"grasp_spoon": True, "scoop": True, "dump": True, "place_spoon": True}, r
    assert r["success"] and r["in_target"] >= IN_TARGET and r["spilled"] <= 0.1, r


@pytest.mark.seeds20
@pytest.mark.slow
def test_scripted_solution_succeeds_on_19_of_20_seeds():
    """The privileged scripted solution over seeds 0-19 (library world): goal 95 %."""
    results = {seed: fresh_scripted_solution(seed) for seed in range(20)}
    failed = {s: {k: v for k, v in r.items() if k != "tool"} for s, r in results.items() if not r["success"]}
    assert len(failed) <= 1, failed

"""RoboSeek-Barbecue-v1 (Gen3): the layout's reach search, the coverage predicate (pure, and on
scripted states: oiled 0 % / 100 %, a face too high, skewers pushed off), the stroke motion, the
two steps and their keypoints in both worlds, and a scripted solution through the executor
(privileged: ground-truth keypoints and the ground-truth bristles as the tool point, a test of
the task, never a method). The ManiSkill checks of every registered id are in
tests/test_task_registry.py; the brush's library fix is pinned in tests/test_assets.py."""

import math

import gymnasium as gym
import pytest
import sapien
import torch

import roboseek_ms  # noqa: F401
from roboseek_ms.execute.runner import StepRecord
from roboseek_ms.tasks.kinova_gen3.barbecue import (COVERED, ENV_ID, HALF_STROKE, HEAD_DEPTH, HOVER, OIL_ABOVE,
                                                    grasp_motion, lift_transition, stroke_geometry, stroke_motion)
from roboseek_ms.tasks.motion import CLOSED, stroke
from roboseek_ms.tasks.predicates import coverage, segment_bins, under_face
from roboseek_ms.tasks.steps import step_keypoint_pose
from roboseek_ms.utils.geometry import quat_to_matrix, yaw_quat

from reach_search import best_ik, in_fresh_env, run_scripted  # noqa: E402

STEPS = ["grasp_brush", "brush_skewers"]
HAND = ("end_effector_link", "robotiq_arg2f_base_link", "tcp")  # holds the brush over the food
PAD_HALF = 0.019  # m: the 2F-85's pads reach this far below the TCP


def make(world="library", **kw):
    return gym.make(ENV_ID, robot_uids="kinova_gen3", obs_mode="state_dict", world=world, sim_backend="physx_cpu", **kw)


@pytest.fixture(scope="module")
def env():
    e = make()
    yield e
    e.close()


# ------------------------------------------------------------------ pure pieces
def test_segment_bins_split_each_stick_into_centimetre_bins():
    bins = segment_bins([0.0, 0.0], [0.095, 0.02], [-0.02, 0.02], [0.03, 0.03])
    assert bins.shape == (12, 3)  # 10 bins of 9.5 mm, then 2 of 10 mm
    torch.testing.assert_close(bins[0], torch.tensor([0.00475, -0.02, 0.03]))
    torch.testing.assert_close(bins[10:, 0], torch.tensor([0.005, 0.015]))
    with pytest.raises(ValueError, match="toward \\+x"):
        segment_bins([0.1], [0.0], [0.0], [0.0])


def test_under_face_counts_points_below_the_face_within_the_height_band():
    """A 4 x 2 cm face at z 0.105 over points at z 0.1 (5 mm: in), one outside its footprint, one
    under it 6 mm down (out), one 1 mm above the face (in only with ``below`` >= 1 mm); the face
    tilted 4 mm over its length (a point near its low end in, near its high end out); and seen
    edge-on."""
    face = torch.tensor([[[0.0, 0.0, 0.105], [0.04, 0.0, 0.105], [0.04, 0.02, 0.105], [0.0, 0.02, 0.105]]])
    pts = torch.tensor([[[0.01, 0.01, 0.1], [0.05, 0.01, 0.1], [0.02, 0.01, 0.099], [0.03, 0.01, 0.106]]])
    assert under_face(pts, face, 0.005).tolist() == [[True, False, False, False]]
    assert under_face(pts, face, 0.005, below=0.002).tolist() == [[True, False, False, True]]
    assert under_face(pts, face.flip(1), 0.005).tolist() == [[True, False, False, False]], "either winding"
    tilted = face.clone()
    tilted[0, 1:3, 2] = 0.109  # 4 mm higher at x = 0.04
    near = torch.tensor([[[0.001, 0.01, 0.1005], [0.039, 0.01, 0.1005]]])  # 4.6 and 8.4 mm under it
    assert under_face(near, tilted, 0.005).tolist() == [[True, False]]
    edge_on = torch.tensor([[[0.0, 0.0, 0.1], [0.04, 0.0, 0.1], [0.04, 0.0, 0.12], [0.0, 0.0, 0.12]]])
    assert not under_face(pts, edge_on, 0.05).any()
    oiled = torch.tensor([[True, False, False, True], [False] * 4])
    assert coverage(oiled).tolist() == [0.5, 0.0]


def test_stroke_goes_back_and_forth_in_passes_at_the_start_height():
    start, end = torch.tensor([[0.4, 0.0, 0.2]]), torch.tensor([[0.5, 0.0, 0.2]])
    across = torch.tensor([[0.0, 1.0, 0.0]])
    q = torch.tensor([[0.0, 1.0, 0.0, 0.0]])
    w = stroke(start, end, across, (-0.01, 0.01), q, piece=0.02)
    pos = torch.stack([x.pos[0] for x in w])
    assert all(x.gripper == CLOSED for x in w)
    torch.testing.assert_close(pos[0], torch.tensor([0.4, -0.01, 0.2]))
    assert float((pos[:, 2] - 0.2).abs().max()) < 1e-6, "the stroke keeps its height"
    assert float(torch.linalg.norm(pos[1:] - pos[:-1], dim=-1).max()) <= 0.02 + 1e-6, "in pieces"
    torch.testing.assert_close(pos[5], torch.tensor([0.5, -0.01, 0.2]))  # the first pass's end
    torch.testing.assert_close(pos[-1], torch.tensor([0.4, 0.01, 0.2]))  # the second runs back
    with pytest.raises(ValueError, match="at least one pass"):
        stroke(start, end, across, (), q)


def test_stroke_geometry_puts_the_measured_bristles_over_the_food():
    """The TCP's stroke is the bristles' point (the head's top, ``HEAD_DEPTH`` over the face) less
    the tool point turned into the hand's orientation; a tool point measured off the brush (further than its length) falls back on the nominal one."""
    q = torch.tensor([[0.0, 1.0, 0.0, 0.0]])  # pointing down: the TCP's x is the world's, its z down
    food = torch.tensor([[0.55, 0.0, 0.13]])
    tool = torch.tensor([[0.07, 0.0, 0.03]])
    rec = StepRecord("grasp_brush", food, q, food, q, torch.ones(1, dtype=torch.bool), tool_offset=tool)
    start, end, across, _ = stroke_geometry(food, q, {"grasp_brush": rec})
    bristles_start = start + torch.tensor([[0.07, 0.0, -0.03]])
    torch.testing.assert_close(bristles_start, torch.tensor([[0.55 - HALF_STROKE, 0.0, 0.13 + HEAD_DEPTH + HOVER]]))
    torch.testing.assert_close(end - start, torch.tensor([[2 * HALF_STROKE, 0.0, 0.0]]))
    far = StepRecord("grasp_brush", food, q, food, q, rec.held, tool_offset=torch.tensor([[0.0, 0.4, 0.0]]))
    none = StepRecord("grasp_brush", food, q, food, q, rec.held)
    torch.testing.assert_close(stroke_geometry(food, q, {"grasp_brush": far})[0],
                               stroke_geometry(food, q, {"grasp_brush": none})[0])
    with pytest.raises(KeyError, match="grasp_brush"):
        stroke_geometry(food, q, {})


# ------------------------------------------------------------------ the layout
def true_grasp_record(u) -> StepRecord:
    """grasp_brush's record as if the hand had closed exactly at the ground-truth keypoint, with
    the ground-truth bristles as its tool point (privileged: the layout search only)."""
    gp, gq = step_keypoint_pose(u, "grasp_brush")
    b, _ = u.keypoint_pose("basting_brush", "bristles")
    off = (quat_to_matrix(gq).transpose(-1, -2) @ (b - gp)[..., None])[..., 0]
    return StepRecord("grasp_brush", gp, gq, gp, gq, torch.ones(len(gp), dtype=torch.bool), tool_offset=off)


def reach_rows(env, seeds=range(6)) -> list:
    """The reach search the layout was found by, kept as a test: over the placements of
    ``seeds``, IK (six starts) on every pose of the brush's grasp (over it, the back-off point,
    in), the lift's pieces and the stroke (over the food, down, every piece of every pass, up).
    Returns rows (seed, point, position error m, rotation error rad, what it hits: arm links within
    4 cm of the grill's box or under the table top, and "pads" where the stroke's pads come within
    5 mm of the food's top)."""
    u = env.unwrapped
    poses, where = [], []
    for seed in seeds:
        env.reset(seed=seed)
        gp, gq = step_keypoint_pose(u, "grasp_brush")
        pts = [(f"grasp {i}", w.pos[0], w.quat[0]) for i, w in enumerate(grasp_motion(gp, gq, {})) if not w.hold]
        pts += [(f"lift {i}", w.pos[0], w.quat[0]) for i, w in enumerate(lift_transition(None, gp, gq, None, None, {}))
                if not w.hold]
        fp, fq = step_keypoint_pose(u, "brush_skewers")
        pts += [(f"stroke {i}", w.pos[0], w.quat[0])
                for i, w in enumerate(stroke_motion(fp, fq, {"grasp_brush": true_grasp_record(u)})) if not w.hold]
        poses += [(p, q) for _, p, q in pts]
        g = u.grill.pose
        food_top = float(u.bin_points()[0, :, 2].max())
        where += [(seed, name, g.p[0].double(), g.q[0].double(), food_top) for name, _, _ in pts]
    model, q, pe, re = best_ik("kinova_gen3", poses)
    links = model.chain.forward(q, all_links=True)
    lo = torch.tensor([*u.rack_lo, 0.0], dtype=torch.float64) - 0.04
    hi = torch.tensor([*u.rack_hi, u.rack_top], dtype=torch.float64) + 0.04
    rows = []
    for i, (seed, point, gpos, gquat, food_top) in enumerate(where):
        hit = []
        R = quat_to_matrix(gquat[None])[0]
        for name, T in links.items():
            if name in HAND or name == model.chain.root:
                continue
            p = T[i, :3, 3]
            local = R.T @ (p - gpos)
            if bool(((local > lo) & (local < hi)).all()) or float(p[2]) < 0.0:
                hit.append(name)
        if point.startswith("stroke") and float(links["tcp"][i, 2, 3]) - PAD_HALF < food_top + 0.005:
            hit.append("pads")
        rows.append((seed, point, float(pe[i]), float(re[i]), hit))
    return rows


def test_layout_the_gen3_reaches_the_brush_the_lift_and_every_pass_of_the_stroke(env):
    rows = reach_rows(env)
    misses = [(s, n, round(pe * 1e3, 1), round(re, 3), hit) for s, n, pe, re, hit in rows
              if not (pe < 0.005 and re < 0.05 and not hit)]
    assert not misses, misses
    assert sum(n.startswith("stroke") for _, n, *_ in rows) >= 6 * 4 * 10, "every pass's pieces were searched"


# ------------------------------------------------------------------ the env
def test_place_brush_is_an_opt_in_third_step_and_a_bad_value_is_refused():
    e = make(place_brush=True)
    try:
        u = e.unwrapped
        assert u.step_names == [*STEPS, "place_brush"]
        step = u.step_by_name("place_brush")
        assert step.frame == "grasp_brush" and step.gripper == "release" and not step.perceived
        e.reset(seed=3)
        rest, _ = u.keypoint_pose("basting_brush", "rest")
        grasp, _ = u.keypoint_pose("basting_brush", "grasp")
        torch.testing.assert_close(rest, grasp)  # where it lies now is where it lay
        assert not bool(u.evaluate()["step_success/place_brush"][0]), "lying where it lay is not put back"
        start = u.brush.pose
        p = start.p[0].tolist()
        u.brush.set_pose(sapien.Pose([p[0], p[1], p[2] + 0.1], start.q[0].tolist()))
        assert not bool(u.evaluate()["step_success/place_brush"][0]), "in the air"
        u.brush.set_pose(sapien.Pose([p[0] + 0.03, p[1], p[2]], start.q[0].tolist()))
        assert bool(u.evaluate()["step_success/place_brush"][0]), "lifted, then down 3 cm from where it lay"
        u.brush.set_pose(sapien.Pose([p[0] + 0.08, p[1], p[2]], start.q[0].tolist()))
        assert not bool(u.evaluate()["step_success/place_brush"][0]), "8 cm off"
    finally:
        e.close()
    with pytest.raises(ValueError, match="place_brush must be True or False"):
        make(place_brush="yes")


def test_both_worlds_build_reset_and_expose_the_two_steps(env):
    from roboseek_ms.execute.robot import robot_view
    from roboseek_ms.perception.geometry import top_down_across_quat, view_points

    real = make("proxy-real")
    try:
        for e in (env, real):
            u = e.unwrapped
            assert u.step_names == STEPS
            assert u.step_by_name("brush_skewers").tool == ("basting_brush", "bristles")
            obs, info = e.reset(seed=0)
            assert set(obs["extra"]) >= {"tcp_pose", "brush_pose", "skewers_pose", "coverage"}
            assert not bool(info["success"][0]) and float(info["coverage"][0]) == 0.0
            assert bool(info["skewers_on_rack"][0])
            gp, gq = u.keypoint_pose("basting_brush", "grasp")
            R = quat_to_matrix(gq)[0]
            brush_x = quat_to_matrix(u.brush.pose.q)[0, :, 0]
            assert float(R[2, 2]) == pytest.approx(-1.0, abs=1e-5), "top-down"
            assert abs(float(R[:, 1] @ brush_x)) < 1e-5 and abs(float(R[2, 1])) < 1e-5, "closing level, across"
            assert float(gp[0, 2]) > PAD_HALF + 0.005, "the pads clear the table"
            fp, _ = u.keypoint_pose("skewers", "food_top")
            assert float(fp[0, 2]) == pytest.approx(float(u.bin_points()[0, :, 2].max()), abs=1e-4)
            assert float(fp[0, 2]) > u.rack_top + 0.02, "on the food, over the rack"
        # the perception rule sees the brush's axis where the ground truth has it
        u = env.unwrapped
        env.reset(seed=0)
        view = robot_view(env, 0).camera()[0]
        gp, gq = u.keypoint_pose("basting_brush", "grasp")
        seen = quat_to_matrix(torch.as_tensor(top_down_across_quat(view_points(view), gp[0].numpy()),
                                              dtype=torch.float32)[None])[0]
        assert abs(float(seen[:, 0] @ quat_to_matrix(gq)[0, :, 0])) > math.cos(0.15)
        phys = real.unwrapped.world_params["physics"]
        assert set(phys) >= {"friction_scale", "mass_scale"}
    finally:
        real.close()


def _brush_over(u, xy, gap: float):
    """Put the brush (not stepping the physics) with its bristles' face centred over ``xy``,
    ``gap`` m over the food's top, its axis along the world's x."""
    face = u.face.mean(0)
    top = float(u.bin_points()[0, :, 2].max())
    p = [float(xy[0] - face[0]), float(xy[1] - face[1]), top + gap - float(face[2])]
    u.brush.set_pose(sapien.Pose(p, yaw_quat(torch.zeros(1))[0].tolist()))


def test_coverage_on_scripted_states(env):
    """Oiled 0 % at reset; the face swept 8 mm over every bin oils none; 3 mm over, all of them
    (the step's predicate, not the task: the brush is not held); then the skewers pushed 3 cm
    along the rack fail the step; and a reset clears the oil."""
    u = env.unwrapped
    env.reset(seed=2)
    assert float(u.get_info()["coverage"][0]) == 0.0
    bins = u.bin_points()[0]
    for gap in (OIL_ABOVE + 0.003, HOVER):
        for b in bins:
            _brush_over(u, b[:2].tolist(), gap)
            info = u.evaluate()
        if gap > OIL_ABOVE:
            assert float(info["coverage"][0]) == 0.0
    assert float(info["coverage"][0]) == 1.0 >= COVERED
    assert bool(info["step_success/brush_skewers"][0]) and not bool(info["brush_held"][0])
    assert not bool(info["success"][0]), "the brush not held"
    state = u.get_state_dict()
    p = u.skewers.pose.p[0].tolist()
    u.skewers.set_pose(sapien.Pose([p[0] + 0.03, p[1], p[2]], u.skewers.pose.q[0].tolist()))
    info = u.evaluate()
    assert float(info["skewers_moved"][0]) == pytest.approx(0.03, abs=1e-4)
    assert not bool(info["step_success/brush_skewers"][0])
    u.set_state_dict(state)  # the oil and the skewers' start come back with the state
    info = u.evaluate()
    assert float(info["coverage"][0]) == 1.0 and float(info["skewers_moved"][0]) < 1e-3
    env.reset(seed=2)
    assert float(u.get_info()["coverage"][0]) == 0.0


def test_the_sim_world_finds_the_bins_the_face_and_the_bristles_on_reconstructed_packages(tmp_path):
    """A reconstructed package carries ``top`` and ``center`` only (reconstruct/build.py) and no
    ``bristle_face``: the food's bins, the bristles' face and their keypoint then come from the
    collision surfaces. Here the library's packages stripped so: the same bins, the face within
    3 mm of the library's (its bounding rectangle), the bristles within 2 mm."""
    import json
    import shutil

    from roboseek_ms.tasks.world import library_packages

    packages = {}
    for name, src in library_packages(("basting_brush", "grill", "skewers")).items():
        dst = tmp_path / name
        shutil.copytree(src, dst)
        meta = json.loads((dst / "asset.json").read_text())
        top = max(v["position"][2] for v in meta["keypoints"].values())
        meta["keypoints"] = {"top": {"link": name, "position": [0.0, 0.0, top]},
                             "center": {"link": name, "position": [0.0, 0.0, 0.02]}}
        meta.pop("bristle_face", None)
        (dst / "asset.json").write_text(json.dumps(meta))
        packages[name] = dst
    sim = make("sim", packages=packages)
    try:
        ref = make()
        try:
            s, r = sim.unwrapped, ref.unwrapped
            torch.testing.assert_close(s.bins, r.bins)
            assert float((s.face - r.face).abs().max()) < 0.003, (s.face, r.face)
            sim.reset(seed=2)
            ref.reset(seed=2)
            sb, _ = s.keypoint_pose("basting_brush", "bristles")
            rb, _ = r.keypoint_pose("basting_brush", "bristles")
            assert float(torch.linalg.norm(sb - rb)) < 0.002
            assert float(s.get_info()["coverage"][0]) == 0.0
        finally:
            ref.close()
    finally:
        sim.close()


# ------------------------------------------------------------------ scripted solution
def scripted_solution(env, seed: int) -> dict:
    """PRIVILEGED (tests only, never a method): the executor under the boundary with the env's
    ground-truth keypoints and the ground-truth bristles as the tool point, the IK reacher.
    Returns the judge's verdicts."""
    u, judged, out, info = run_scripted(env, seed)
    return {"success": bool(info["success"][0]), "steps": judged, "coverage": float(info["coverage"][0]),
            "moved": float(info["skewers_moved"][0]), "tool": out["memory"]["grasp_brush"].tool_offset}


def fresh_scripted_solution(seed: int, **kw) -> dict:
    return in_fresh_env(lambda: make(**kw), scripted_solution, seed)


def test_scripted_solution_oils_the_skewers_and_puts_the_brush_back_on_one_seed():
    """Seed 1 (library world, the IK reacher), with the optional third step: the brush grasped,
    the bristles measured in the hand (ahead along the TCP's x and below it), the food oiled, the
    skewers left where they lay, the brush let go where it lay (place_brush, derived in the
    grasp's end TCP frame). The two-step task's seeds run in the 20-seed test."""
    r = fresh_scripted_solution(1, place_brush=True)
    tool = r["tool"][0]
    assert 0.05 < float(tool[0]) < 0.09 and 0.015 < float(tool[2]) < 0.03, tool
    assert r["steps"] == {"grasp_brush": True, "brush_skewers": True, "place_brush": True}, r
    assert r["success"] and r["coverage"] >= COVERED and r["moved"] <= 0.01, r


@pytest.mark.seeds20
@pytest.mark.slow
def test_scripted_solution_succeeds_on_19_of_20_seeds():
    """The privileged scripted solution over seeds 0-19 (library world): goal 95 %."""
    results = {seed: fresh_scripted_solution(seed) for seed in range(20)}
    failed = {s: {k: v for k, v in r.items() if k != "tool"} for s, r in results.items() if not r["success"]}
    assert len(failed) <= 1, failed


def test_a_registered_reconstruction_answers_food_top_at_the_food_sections_middle(tmp_path, env):
    """brush_skewers is perceived on ``food_top``, a keypoint the task derives from its bins; a
    reconstructed package has ``top`` and ``center`` only, so the method's registration must find it
    another way (the pipeline stopped there: "package 'skewers' has none of the keypoints
    ['food_top']"). Through the task's aliases the registered model answers ``center_top``: here
    the library skewers stripped to a reconstruction's keypoints (``center`` at the surface's centre
    of mass, ``top`` over the frame's origin), within 1 cm of the bins' middle and 3 mm of the food's
    top; its ``top`` alone is further off."""
    import json
    import shutil

    import numpy as np
    import trimesh

    from roboseek_ms.perception.registration import PackageModel
    from roboseek_ms.tasks.world import library_packages

    src = library_packages(("skewers",))["skewers"]
    dst = tmp_path / "skewers"
    shutil.copytree(src, dst)
    meta = json.loads((dst / "asset.json").read_text())
    link = meta["links"][0]
    mesh = trimesh.util.concatenate([trimesh.load(dst / rel, force="mesh") for rel in link["collision_parts"]])
    top = float(mesh.bounds[1, 2])
    meta["keypoints"] = {"top": {"link": link["name"], "position": [0.0, 0.0, top]},
                         "center": {"link": link["name"], "position": [float(x) for x in mesh.center_mass]}}
    (dst / "asset.json").write_text(json.dumps(meta))
    model = PackageModel.from_package(dst)
    u = env.unwrapped
    truth = u.bins.mean(0).cpu().numpy()  # the derived food_top in the skewers' frame
    got = model.keypoint(u.KEYPOINT_ALIASES["skewers"]["food_top"])
    assert np.linalg.norm(got[:2] - truth[:2]) < 0.01, (got, truth)
    assert abs(got[2] - truth[2]) < 0.003, (got, truth)
    assert np.linalg.norm(model.keypoint(("top",))[:2] - truth[:2]) > np.linalg.norm(got[:2] - truth[:2])

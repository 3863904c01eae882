"""Perception on one trial's view: orientation from the point cloud, pointing priors (the VLM
stand-in and answer files), registration of a package into the view, and the worlds' settings."""

import json

import numpy as np
import pytest
import torch

from roboseek_ms.perception.camera import CameraView, PerceptionError, project
from roboseek_ms.perception.geometry import front_quat, orientation, pitched, top_down_across_quat
from roboseek_ms.perception.pointing import FilePointer, OraclePointer
from roboseek_ms.tasks.steps import TaskStep
from roboseek_ms.tasks.world import RobotGap, check_world
from roboseek_ms.utils.geometry import quat_to_matrix


def _R(q):
    return quat_to_matrix(torch.as_tensor(q, dtype=torch.float64)).numpy()


def test_front_quat_approaches_against_the_normal_that_faces_the_robot_level_with_y_up():
    rng = np.random.default_rng(0)
    # a vertical wall at x = 0.7 facing the robot (-x), turned 0.2 rad about z
    a = 0.2
    n = np.array([-np.cos(a), -np.sin(a), 0.0])
    u = np.array([-np.sin(a), np.cos(a), 0.0])
    pts = np.array([0.7, 0.0, 0.1]) + rng.uniform(-0.06, 0.06, (500, 1)) * u + rng.uniform(-0.06, 0.06, (500, 1)) * [0, 0, 1]
    R = _R(front_quat(pts, np.array([0.7, 0.0, 0.1])))
    np.testing.assert_allclose(R[:, 2], -n, atol=1e-6)  # the approach axis into the wall
    np.testing.assert_allclose(R[:, 1], [0, 0, 1], atol=1e-6)  # the TCP's y up
    with pytest.raises(PerceptionError, match="faces up"):
        front_quat(np.c_[rng.uniform(-0.05, 0.05, (200, 2)), np.zeros(200)], np.zeros(3))


def test_a_pitched_front_approach_points_down_into_the_wall_about_the_bar():
    """The step's ``tilt`` (the Piper's handle grasp): the approach pitched down from the level
    one, the TCP's x (along a handle's bar) kept."""
    q = np.array([0.5, 0.5, 0.5, 0.5])  # approach +x, y up, x along y: a front facing the robot
    R0, R = _R(q), _R(pitched(q, 0.47))
    np.testing.assert_allclose(R[:, 0], R0[:, 0], atol=1e-9)
    np.testing.assert_allclose(R[:, 2], [np.cos(0.47), 0.0, -np.sin(0.47)], atol=1e-9)


def test_top_down_across_closes_the_fingers_across_the_long_axis():
    rng = np.random.default_rng(1)
    yaw = 0.6
    d = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    pts = np.array([0.5, -0.3, 0.0]) + rng.uniform(-0.08, 0.08, (400, 1)) * d + rng.normal(0, 0.006, (400, 3)) * [1, 1, 0]
    pts[:, 2] = rng.uniform(0.006, 0.03, 400)
    R = _R(top_down_across_quat(pts, np.array([0.5, -0.3, 0.02])))
    np.testing.assert_allclose(R[:, 2], [0, 0, -1], atol=1e-6)  # pointing down
    assert abs(R[:, 0] @ d) > 0.99, "TCP x along the long axis: the fingers (y) close across it"
    with pytest.raises(PerceptionError, match="above the table"):
        top_down_across_quat(pts, np.array([2.0, 2.0, 0.0]))


def _flat_view(z=0.8, w=64, h=48):
    K = np.array([[60.0, 0, w / 2], [0, 60.0, h / 2], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking straight down
    T[2, 3] = z
    depth = np.full((h, w), z, np.float32)
    depth[:, : w // 8] = 0.0  # a strip with no readings
    return CameraView(np.zeros((h, w, 3), np.uint8), depth, K, T)


STEP = TaskStep("grasp_banana", "banana", "grasp", "open_then_close", reward=lambda e: 0, success=lambda e: 0)


def test_the_oracle_points_where_the_truth_projects_on_the_true_view_and_adds_its_noise():
    view = _flat_view()
    truth = np.array([0.05, 0.02, 0.0])
    exact = OraclePointer(lambda s, e: truth, lambda: [view], pixel_noise=0.0, wrong_part_prob=0.0)
    np.testing.assert_allclose(exact.pixel(STEP, view), project(truth, view)[0], atol=1e-9)
    noisy = OraclePointer(lambda s, e: truth, lambda: [view], pixel_noise=4.0, wrong_part_prob=0.0, seed=3)
    offs = np.array([noisy.pixel(STEP, view) - project(truth, view)[0] for _ in range(400)])
    assert offs.std(0) == pytest.approx([4.0, 4.0], rel=0.15)
    wrong = OraclePointer(lambda s, e: truth, lambda: [view], pixel_noise=0.0, wrong_part_prob=1.0,
                          distractors=lambda s, e: [np.array([-0.05, -0.02, 0.0])])
    np.testing.assert_allclose(wrong.pixel(STEP, view), project([-0.05, -0.02, 0.0], view)[0], atol=1e-9)
    assert wrong.last_wrong


def test_prior_files_are_checked_naming_the_file_the_step_and_the_value(tmp_path):
    view = _flat_view()
    f = tmp_path / "answers.json"
    f.write_text(json.dumps({"grasp_banana": "<point>[[40, 20]]</point>"}))
    np.testing.assert_allclose(FilePointer(f, ["grasp_handle", "grasp_banana"]).pixel(STEP, view), [40, 20])
    f.write_text(json.dumps({"open_oven": "<point>[[40, 20]]</point>"}))
    with pytest.raises(PerceptionError, match=r"answers.json: answers for unknown step\(s\) \['open_oven'\]"):
        FilePointer(f, ["grasp_banana"])
    f.write_text(json.dumps({"grasp_banana": "<point>[[400, 20]]</point>"}))
    with pytest.raises(PerceptionError, match=r"answers.json: step 'grasp_banana': point \[400.0, 20.0\].*outside"):
        FilePointer(f, ["grasp_banana"]).pixel(STEP, view)
    f.write_text(json.dumps({"grasp_banana": "<point>[[2, 20]]</point>"}))  # on the strip without depth
    with pytest.raises(PerceptionError, match=r"answers.json: step 'grasp_banana': point \[2.0, 20.0\]"):
        FilePointer(f, ["grasp_banana"]).pixel(STEP, view)
    other = TaskStep("grasp_handle", "drawer_cabinet", "handle", "open_then_close", reward=lambda e: 0, success=lambda e: 0)
    f.write_text(json.dumps({"grasp_banana": "<point>[[40, 20]]</point>"}))
    with pytest.raises(PerceptionError, match=r"no answer for step 'grasp_handle'"):
        FilePointer(f, ["grasp_handle", "grasp_banana"]).pixel(other, view)


def test_orientation_rules_are_named():
    with pytest.raises(PerceptionError, match="unknown orientation rule 'sideways'"):
        orientation("sideways", _flat_view(), np.zeros(3))
    np.testing.assert_allclose(orientation("down", _flat_view(), np.zeros(3)), [0, 1, 0, 0])
    with pytest.raises(ValueError, match="orient 'sideways'"):
        TaskStep("s", "banana", "grasp", "closed", reward=lambda e: 0, success=lambda e: 0, orient="sideways")
    with pytest.raises(ValueError, match="derived step.*needs a nominal offset"):
        TaskStep("s", "banana", "grasp", "closed", reward=lambda e: 0, success=lambda e: 0, frame="x")


def test_the_robot_gap_is_checked_and_can_be_switched_off():
    with pytest.raises(ValueError, match=r"RobotGap.latency_steps.*\(3, 1\)"):
        RobotGap(latency_steps=(3, 1))
    with pytest.raises(ValueError, match=r"RobotGap.encoder_noise.*-0.1"):
        RobotGap(encoder_noise=-0.1)
    with pytest.raises(ValueError, match=r"unknown field\(s\) \['backlash'\]"):
        RobotGap.coerce({"backlash": 0.1})
    off = RobotGap.coerce(False)
    assert off.latency_steps == (0, 0) and off.encoder_noise == 0 and off.pd_gain_scale == (1.0, 1.0)
    assert RobotGap.coerce(None) == RobotGap()
    with pytest.raises(ValueError, match=r"unknown world 'real'; valid: \['sim', 'library', 'proxy-real'\]"):
        check_world("real")


def test_a_point_lifted_onto_the_table_beside_an_object_snaps_onto_it():
    from roboseek_ms.perception.geometry import snap_to_object, view_points

    view = _flat_view()
    view.depth[20:24, 40:44] = 0.78  # a 2 cm high object
    top = view_points(view)
    top = top[top[:, 2] > 0.01]
    on_table = np.array([top[:, 0].mean() + 0.015, top[:, 1].mean(), 0.0])
    snapped = snap_to_object(view, on_table)
    assert snapped[2] == pytest.approx(0.02, abs=1e-4)
    assert np.linalg.norm(snapped[:2] - on_table[:2]) < 0.03
    far = np.array([top[:, 0].mean() + 0.2, top[:, 1].mean(), 0.0])
    np.testing.assert_allclose(snap_to_object(view, far), far)  # nothing within reach: as it is
    np.testing.assert_allclose(snap_to_object(view, snapped), snapped)  # above the table: as it is


def test_point_to_plane_icp_recovers_a_known_pose_and_repeats_it_exactly():
    from scipy.spatial import cKDTree
    from scipy.spatial.transform import Rotation

    from roboseek_ms.perception.registration import icp_point_to_plane, surface_normals

    rng = np.random.default_rng(0)
    # a box-like model: three faces of a 10 x 6 x 4 cm box
    faces = [np.c_[rng.uniform(-.05, .05, 800), rng.uniform(-.03, .03, 800), np.full(800, .02)],
             np.c_[np.full(600, .05), rng.uniform(-.03, .03, 600), rng.uniform(-.02, .02, 600)],
             np.c_[rng.uniform(-.05, .05, 600), np.full(600, .03), rng.uniform(-.02, .02, 600)]]
    model = np.concatenate(faces)
    tree = cKDTree(model)
    normals = surface_normals(model, tree)
    inner = (np.abs(model[:800, 0]) < 0.02) & (np.abs(model[:800, 1]) < 0.005)  # 2.5 cm from every edge
    assert inner.sum() > 20 and np.abs(normals[:800][inner, 2]).min() > 0.99, "the top face's normals are vertical"
    T_true = np.eye(4)  # scene -> model
    T_true[:3, :3] = Rotation.from_rotvec([0.0, 0.0, 0.12]).as_matrix()
    T_true[:3, 3] = [0.008, -0.006, 0.003]
    scene = (model[::3] - T_true[:3, 3]) @ T_true[:3, :3] + rng.normal(0, 0.0005, (len(model[::3]), 3))
    T, fit, rmse = icp_point_to_plane(scene, model, normals, tree, 0.02, np.eye(4))
    np.testing.assert_allclose(T, T_true, atol=2e-3)
    assert fit > 0.98 and rmse < 0.002
    T2, fit2, rmse2 = icp_point_to_plane(scene, model, normals, tree, 0.02, np.eye(4))
    assert np.array_equal(T, T2) and (fit, rmse) == (fit2, rmse2)
    # pairs beyond the distance are not paired: from far off nothing is found
    far = np.eye(4)
    far[:3, 3] = [0.5, 0.0, 0.0]
    assert icp_point_to_plane(scene, model, normals, tree, 0.02, far)[1] == 0.0


def _box_view(lo, hi, eye, look, size=(120, 160), f=150.0):
    """A depth image of an axis-aligned box (lo, hi) from ``eye`` looking at ``look`` (ray-slab
    intersections; pixels that miss it have no reading)."""
    from roboseek_ms.perception.camera import CameraView

    z = np.asarray(look, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = np.stack([x, np.cross(z, x), z], -1), eye
    h, w = size
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    v, u = np.mgrid[0:h, 0:w]
    d = np.stack([(u + 0.5 - w / 2) / f, (v + 0.5 - h / 2) / f, np.ones((h, w))], -1) @ T[:3, :3].T
    with np.errstate(divide="ignore"):
        t1, t2 = (lo - eye) / d, (hi - eye) / d
    near, far = np.minimum(t1, t2).max(-1), np.maximum(t1, t2).min(-1)
    depth = np.where((near <= far) & (near > 0), near, 0.0).astype(np.float32)  # d has camera z 1
    return CameraView(np.zeros((h, w, 3), np.uint8), depth, K, T)


def test_registration_pairs_the_view_with_the_near_side_of_a_thin_bar():
    """A handle bar 12 mm thick seen from the front and above: paired with the whole closed
    surface, the view's points of the bar's front face found its back face from one of four seeds
    (the bar registered 12 mm toward the camera; the drawers' handles sat 5-11 mm toward it with
    the exact geometry). With the surface the camera could see, every seed lands within 2 mm
    (plain least squares here: the Cauchy weights alone mend this one case)."""
    import trimesh

    from roboseek_ms.perception.registration import PackageModel, register

    ext = np.array([0.012, 0.10, 0.02])
    box = trimesh.creation.box(ext)
    pts, face = trimesh.sample.sample_surface(box, 4000, seed=0)
    kp = np.array([-0.006, 0.0, 0.0])  # the front face's middle, toward the camera
    where = np.array([0.5, 0.0, 0.2])
    view = _box_view(where - ext / 2, where + ext / 2, np.array([0.2, 0.05, 0.35]), where)
    errs = {}
    for vis in (False, True):
        m = PackageModel("bar", np.asarray(pts), {"handle": kp}, 0.06, normals=np.asarray(box.face_normals[face]))
        errs[vis] = []
        for off in ([-0.008, 0, 0], [0.008, 0.0, 0.0], [0, 0.01, 0.005], [-0.005, -0.01, 0]):
            r = register(m, view, where + kp + off, ["handle"], table_z=-1.0, visibility=vis, robust=None)
            errs[vis].append(float(np.linalg.norm(r.pose[:3, :3] @ kp + r.pose[:3, 3] - where - kp)))
    assert max(errs[True]) < 0.002, errs
    assert max(errs[False]) > 0.008, errs  # the flaw the visible surface mends, as it was


def test_coverage_reads_the_models_side_of_the_match_that_clutter_does_not_lower():
    """A small block beside a wide slab in the crop: most of the crop's points are the slab's, so
    the registration's fitness is low, while the block's visible surface is covered by depth points
    (coverage near 1); moved off by 3 cm, the block's model is not covered."""
    import trimesh

    from roboseek_ms.execute.episode import KeypointSource
    from roboseek_ms.perception.registration import PackageModel, coverage, register

    ext = np.array([0.04, 0.04, 0.03])
    box = trimesh.creation.box(ext)
    pts, face = trimesh.sample.sample_surface(box, 3000, seed=0)
    where = np.array([0.5, 0.0, 0.05])
    eye = np.array([0.2, 0.05, 0.45])
    block = _box_view(where - ext / 2, where + ext / 2, eye, where)
    slab = _box_view(np.array([0.42, -0.2, 0.0]), np.array([0.62, 0.2, 0.01]), eye, where)
    both = np.where(block.depth > 0, block.depth, slab.depth)
    view = type(block)(block.rgb, both, block.K, block.cam_to_world)
    kp = np.array([0.0, 0.0, ext[2] / 2])
    m = PackageModel("block", np.asarray(pts), {"top": kp}, 0.03, normals=np.asarray(box.face_normals[face]))
    r = register(m, view, where + kp + [0.005, -0.004, 0.0], ["top"], table_z=-1.0, crop=0.1)
    assert np.linalg.norm(r.pose[:3, :3] @ kp + r.pose[:3, 3] - where - kp) < 0.003
    assert r.fitness < 0.25 and r.coverage > 0.9, (r.fitness, r.coverage)
    from roboseek_ms.perception.geometry import view_points

    near = view_points(view)
    off = r.pose.copy()
    off[:3, 3] += [0.0, 0.03, 0.0]
    assert coverage(m, view, near, off, 0.01) < 0.5
    assert not KeypointSource(None).accepts(r, 0.0), "the check is the fitness's: coverage is reported only"


def test_a_packages_model_has_outward_normals():
    """The model's normals come from its collision parts' faces, turned outward: on the library
    bread's top they point up, at its lowest points down."""
    from roboseek_ms.perception.registration import PackageModel
    from roboseek_ms.tasks.world import library_packages

    m = PackageModel.from_package(library_packages(("bread",))["bread"], n=2000)
    assert m.normals.shape == m.points.shape
    np.testing.assert_allclose(np.linalg.norm(m.normals, axis=-1), 1.0, atol=1e-6)
    z = m.points[:, 2]
    assert np.median(m.normals[z >= np.quantile(z, 0.98), 2]) > 0.9
    assert np.median(m.normals[z <= np.quantile(z, 0.02), 2]) < -0.9

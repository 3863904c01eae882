"""Perception: project / lift, the noisy oracle, VLM answer files, priors -> attention space."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from roboseek_ms.perception import (
    CameraView,
    FileProvider,
    KeypointProposal,
    NoisyOracle,
    PerceptionError,
    lift,
    package_distractors,
    package_keypoints,
    parse_points,
    pose_from_vector,
    prior_to_attention_pose,
    prior_to_attention_space,
    project,
    viewing_ray,
)
from roboseek_ms.perception.camera import PerceptionFailure
from roboseek_ms.reconstruct.capture import (
    CaptureConfig,
    DepthNoise,
    apply_depth_noise,
    library_scene,
    link_poses,
    load_capture,
    look_at,
    object_bounds,
    render_capture,
)
from roboseek_ms.reconstruct.package import read_package

W, H = 640, 480
K = np.array([[500.0, 0.0, W / 2], [0.0, 500.0, H / 2], [0.0, 0.0, 1.0]])


def plane_view(eye=(0.45, 0.1, 0.55), target=(0.0, 0.0, 0.0), K=K, w=W, h=H) -> CameraView:
    """A camera looking at the table plane z = 0, with its analytic depth (pixel centres at i + 0.5)."""
    T = look_at(eye, target)
    vv, uu = np.mgrid[0:h, 0:w].astype(float) + 0.5
    rays = np.stack([uu, vv, np.ones_like(uu)], -1) @ np.linalg.inv(K).T  # camera z = 1
    dz = rays @ T[2, :3]  # world z component of each ray
    depth = np.where(dz < 0, -T[2, 3] / np.where(dz < 0, dz, -1.0), 0.0).astype(np.float32)
    return CameraView(np.zeros((h, w, 3), np.uint8), depth, K, T)


@pytest.fixture(scope="module")
def view():
    return plane_view()


# ----------------------------------------------------------------------------- project / lift


def test_project_lift_round_trip_on_a_plane(view):
    rng = np.random.default_rng(0)
    pts = np.concatenate([rng.uniform([-0.15, -0.15], [0.15, 0.15], (200, 2)), np.zeros((200, 1))], 1)
    uv, z = project(pts, view)
    assert uv.shape == (200, 2) and z.shape == (200,) and np.all(z > 0)
    assert np.any(np.abs(uv - np.round(uv)) > 0.1)  # sub-pixel positions, not only pixel centres
    back = lift(uv, view)
    assert np.abs(back - pts).max() < 1e-6
    # one point in, one out; the camera-frame z is the depth image's
    uv1, z1 = project(pts[0], view)
    assert uv1.shape == (2,) and np.isclose(z1, z[0])
    assert np.abs(lift(uv1, view) - pts[0]).max() < 1e-6
    # pixel (i, j)'s centre is (i + 0.5, j + 0.5): the depth stored there is the plane's depth at it
    i, j = np.floor(uv1).astype(int)
    p_centre = lift([i + 0.5, j + 0.5], view)
    assert abs(p_centre[2]) < 1e-6
    assert np.isclose(project(p_centre, view)[1], view.depth[j, i], atol=1e-6)
    # behind the camera: NaN pixels
    uv_b, z_b = project(view.center - 0.1 * viewing_ray(pts[0], view), view)
    assert z_b < 0 and np.all(np.isnan(uv_b))


def test_window_median_ignores_dropouts_and_outliers():
    v = plane_view(eye=(0.0, 0.0, 0.7))  # looking straight down: constant depth 0.7
    assert np.allclose(v.depth, 0.7)
    uv = np.array([300.3, 200.7])
    truth = lift(uv, v)
    assert abs(truth[2]) < 1e-6
    depth = v.depth.copy()
    i, j = 300, 200
    rng = np.random.default_rng(1)
    win = [(a, b) for a in range(j - 3, j + 4) for b in range(i - 3, i + 4)]
    for k in rng.permutation(len(win))[:18]:  # 18 of the 49 readings around lost, the centre's too
        depth[win[k]] = 0.0
    depth[j, i] = 0.0
    depth[j - 1, i + 1], depth[j + 2, i - 2] = 0.25, 2.5  # two wild readings
    holes = CameraView(v.rgb, depth, v.K, v.cam_to_world)
    assert np.abs(lift(uv, holes) - truth).max() < 1e-6
    with pytest.raises(ValueError, match=r"has no valid depth reading within 0 px"):
        lift([i + 0.5, j + 0.5], holes, window=0)


def test_bad_pixels_raise_clear_errors(view):
    with pytest.raises(ValueError, match=r"^keypoint prior: pixel \(700\.0, 20\.0\) lies outside the 640x480 image$"):
        lift([700.0, 20.0], view)
    for uv in ([-0.5, 10.0], [10.0, 480.0], [np.nan, 3.0]):
        with pytest.raises(ValueError, match="lies outside the 640x480 image"):
            lift(uv, view)
    depth = view.depth.copy()
    depth[100:130, 200:230] = 0.0
    dark = CameraView(view.rgb, depth, view.K, view.cam_to_world)
    with pytest.raises(ValueError, match=r"^keypoint prior: pixel \(215\.0, 115\.0\) has no valid depth reading "
                                         r"within 2 px$"):
        lift([215.0, 115.0], dark)
    with pytest.raises(ValueError, match="lift: window must be an integer >= 0"):
        lift([215.0, 115.0], view, window=-1)


def test_camera_view_checks_its_input(view):
    with pytest.raises(PerceptionError, match="rgb must be uint8"):
        CameraView(np.zeros((H, W, 3), np.float32), view.depth, K, view.cam_to_world)
    with pytest.raises(PerceptionError, match="cam_to_world must be a 4x4 rigid transform"):
        CameraView(view.rgb, view.depth, K, np.eye(4) * 2)
    d = view.depth.copy()
    d[0, 0] = np.nan
    assert CameraView(view.rgb, d, K, view.cam_to_world).depth[0, 0] == 0  # non-finite = no reading


# ------------------------------------------------------------------------------ rendered scene


@pytest.fixture(scope="module")
def bread_scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("bread")
    objs = library_scene(["bread"], library_dir=root / "library")
    cap = load_capture(render_capture(objs, root / "capture", CaptureConfig(
        views=1, width=320, height=240, elevations_deg=(60.0,), noise=None), progress=False))
    pkg = read_package(objs[0].package)
    b = object_bounds(pkg, link_poses(pkg, objs[0].pose))
    top = np.array([(b[0, 0] + b[1, 0]) / 2, (b[0, 1] + b[1, 1]) / 2, b[1, 2]])  # the top of the loaf's ridge
    return cap, pkg, objs[0], top


def test_lift_on_a_rendered_scene(bread_scene):
    cap, _, _, top = bread_scene
    view = CameraView.from_capture(cap, 0)
    assert (view.width, view.height) == (320, 240)
    uv, z = project(top, view)
    assert 0 < uv[0] < 320 and 0 < uv[1] < 240 and z > 0
    assert view.depth[int(uv[1]), int(uv[0])] > 0
    assert np.linalg.norm(lift(uv, view) - top) < 0.003
    # the default RealSense-style noise model on the rendered depth (stored at 1 mm like a capture)
    T = view.cam_to_world
    pts_cam = (np.stack([*np.meshgrid(np.arange(320) + 0.5, np.arange(240) + 0.5), np.ones((240, 320))], -1)
               @ np.linalg.inv(view.K).T) * view.depth[..., None]
    errs = []
    for seed in range(5):
        noisy = apply_depth_noise(view.depth, pts_cam, DepthNoise(), np.random.default_rng(seed))
        noisy = np.round(noisy * 1000) / 1000
        nv = CameraView(view.rgb, noisy, view.K, T)
        errs.append(np.linalg.norm(lift(uv, nv) - top))
    assert max(errs) < 0.005, errs


def test_oracle_without_noise_gives_the_surface_point_of_a_rendered_scene(bread_scene):
    cap, pkg, obj, top = bread_scene
    view = CameraView.from_capture(cap, "000")
    kps = package_keypoints(pkg, obj.pose)
    assert np.linalg.norm(kps["grasp"][0] - top) < 1e-6  # bread's grasp keypoint: the top centre
    assert np.allclose(kps["grasp"][1], [0, 1, 0, 0])
    oracle = NoisyOracle(kps, pixel_noise=0, depth_noise=0, wrong_part_prob=0)
    (p,) = oracle.propose(view, ["grasp"])
    assert p.name == "grasp" and not p.wrong_part
    assert np.linalg.norm(p.point - top) < 0.003
    assert np.allclose(p.quat, kps["grasp"][1])
    # distractors: the bread's part centres, lifted onto its visible surface
    dis = package_distractors(pkg, obj.pose)
    assert dis["grasp"] and all(np.linalg.norm(d - top) >= 0.02 for d in dis["grasp"])
    wrong = NoisyOracle(kps, pixel_noise=0, depth_noise=0, wrong_part_prob=1.0, distractors=dis)
    (q,) = wrong.propose(view, ["grasp"])
    assert q.wrong_part and np.linalg.norm(q.point - top) > 0.005


def test_package_keypoints_follow_the_pose(bread_scene):
    _, pkg, _, _ = bread_scene
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    T[:3, 3] = [0.3, -0.1, 0.05]
    pos, quat = package_keypoints(pkg, T)["grasp"]
    local = np.asarray(pkg["keypoints"]["grasp"]["position"])
    assert np.allclose(pos, T[:3, :3] @ local + T[:3, 3])
    R = Rotation.from_quat([quat[1], quat[2], quat[3], quat[0]]).as_matrix()
    assert np.allclose(R, T[:3, :3] @ Rotation.from_quat([1, 0, 0, 0]).as_matrix())  # wxyz (0,1,0,0) = xyzw (1,0,0,0)


# ------------------------------------------------------------------------------ noisy oracle

TRUE = np.array([0.02, -0.03, 0.0])
OTHERS = [np.array([0.09, 0.05, 0.0]), np.array([-0.08, 0.07, 0.0])]


def _many(view, n, **kw):
    return [NoisyOracle({"grasp": (TRUE, None)}, seed=s, **kw).propose(view, ["grasp"])[0] for s in range(n)]


def test_oracle_without_noise_is_exact(view):
    (p,) = NoisyOracle({"grasp": TRUE}, pixel_noise=0, depth_noise=0, wrong_part_prob=0).propose(view, ["grasp"])
    assert np.abs(p.point - TRUE).max() < 1e-6 and p.quat is None
    assert np.allclose(p.uv, project(TRUE, view)[0])


def test_oracle_pixel_and_depth_noise_have_the_configured_std(view):
    uv0 = project(TRUE, view)[0]
    props = _many(view, 400, pixel_noise=4.0, depth_noise=0.0, wrong_part_prob=0.0)
    du = np.array([p.uv for p in props]) - uv0
    assert np.all(np.abs(du.mean(0)) < 1.0)
    assert np.all(np.abs(du.std(0) / 4.0 - 1) < 0.3), du.std(0)
    for p in props:  # each answer lies on the surface under its pixel
        assert abs(p.point[2]) < 1e-6

    props = _many(view, 400, pixel_noise=0.0, depth_noise=0.005, wrong_part_prob=0.0)
    ray = viewing_ray(TRUE, view)
    err = np.array([p.point for p in props]) - TRUE
    along = err @ ray
    assert abs(along.mean()) < 0.001
    assert abs(along.std() / 0.005 - 1) < 0.3, along.std()
    assert np.abs(err - np.outer(along, ray)).max() < 1e-6  # only along the viewing ray

    # one oracle's stream goes on across calls
    o = NoisyOracle({"grasp": TRUE}, seed=3)
    a, b = o.propose(view, ["grasp"])[0], o.propose(view, ["grasp"])[0]
    assert not np.allclose(a.point, b.point)
    assert np.allclose(NoisyOracle({"grasp": TRUE}, seed=3).propose(view, ["grasp"])[0].point, a.point)


def test_oracle_wrong_part_rate(view):
    props = _many(view, 800, pixel_noise=0.0, depth_noise=0.0, wrong_part_prob=0.25, distractors={"grasp": OTHERS})
    wrong = np.array([p.wrong_part for p in props])
    assert abs(wrong.mean() - 0.25) < 0.06, wrong.mean()
    pts = np.array([p.point for p in props])
    d_true = np.linalg.norm(pts - TRUE, axis=1)
    d_other = np.min([np.linalg.norm(pts - o, axis=1) for o in OTHERS], axis=0)
    assert np.all(d_true[~wrong] < 1e-6) and np.all(d_other[wrong] < 1e-6)
    picked = [int(np.argmin([np.linalg.norm(p.point - o) for o in OTHERS])) for p in props if p.wrong_part]
    assert 0.3 < np.mean(picked) < 0.7  # both distractors used
    # without distractors there is no wrong part to pick
    assert not any(p.wrong_part for p in _many(view, 50, wrong_part_prob=1.0))


def test_oracle_3d_mode_error_std_per_axis(view):
    quat = Rotation.from_euler("x", 30, degrees=True).as_quat()[[3, 0, 1, 2]]
    props = [NoisyOracle({"grasp": (TRUE, quat)}, noise_3d=0.01, seed=s).propose(None, ["grasp"])[0]
             for s in range(500)]
    err = np.array([p.point for p in props]) - TRUE
    assert np.all(np.abs(err.mean(0)) < 0.002)
    assert np.all(np.abs(err.std(0) / 0.01 - 1) < 0.3), err.std(0)
    assert all(p.uv is None and np.allclose(p.quat, quat) for p in props)
    # with a view the answer's projection comes along; the image itself is not used
    (p,) = NoisyOracle({"grasp": TRUE}, noise_3d=0.0).propose(view, ["grasp"])
    assert np.allclose(p.point, TRUE) and np.allclose(p.uv, project(TRUE, view)[0])
    # orientation noise: rotation angle grows with rot_noise
    noisy = [NoisyOracle({"grasp": (TRUE, quat)}, noise_3d=0.0, rot_noise=0.1, seed=s).propose(None, ["grasp"])[0]
             for s in range(200)]
    ang = [2 * np.arccos(min(1.0, abs(float(np.dot(p.quat, quat))))) for p in noisy]
    assert 0.1 < np.mean(ang) < 0.25  # a 3-D Gaussian rotation vector of std 0.1: mean angle ~0.16


def test_oracle_bad_input(view):
    with pytest.raises(ValueError, match=r"no keypoint 'spout'; keypoints: \['grasp'\]"):
        NoisyOracle({"grasp": TRUE}).propose(view, ["spout"])
    far = np.array([0.0, -1.5, 0.0])  # in front of the camera, far to its side
    # out of view: a perception failure (the harness ends the trial as failed, the evaluation goes on)
    with pytest.raises(PerceptionFailure, match=r"keypoint prior: pixel .* lies outside the 640x480 image .*'far'.* out of view"):
        NoisyOracle({"far": far}).propose(view, ["far"])
    with pytest.raises(PerceptionFailure, match="lies behind the camera"):
        NoisyOracle({"back": view.center + [0.5, 0.0, 0.5]}).propose(view, ["back"])
    with pytest.raises(ValueError, match="wrong_part_prob must be in"):
        NoisyOracle({"grasp": TRUE}, wrong_part_prob=1.5)
    with pytest.raises(ValueError, match="distractors for unknown keypoint 'lid'"):
        NoisyOracle({"grasp": TRUE}, distractors={"lid": OTHERS})
    with pytest.raises(ValueError, match="image mode needs a view"):
        NoisyOracle({"grasp": TRUE}).propose(None, ["grasp"])


# ------------------------------------------------------------------------------ answer files


def _write(tmp_path, name, data):
    p = tmp_path / name
    p.write_text(data if isinstance(data, str) else json.dumps(data))
    return p


def test_parse_points():
    assert parse_points("<point>[[123, 45]]</point>") == [(123.0, 45.0)]
    assert parse_points("The grasp point is <point>[[123.5, 45], [200, 300]]</point>.") == [(123.5, 45.0), (200.0, 300.0)]
    assert parse_points("[[1, 2], [3, 4]]") == [(1.0, 2.0), (3.0, 4.0)]
    assert parse_points([123, 45]) == [(123.0, 45.0)]
    assert parse_points([[1, 2], [3.5, 4]]) == [(1.0, 2.0), (3.5, 4.0)]
    for bad in ("<point>[[12, ]]</point>", "<point>[[1, 2]] and 3</point>", "nothing", [1, 2, 3], [[1, 2], [3]], True):
        with pytest.raises(ValueError):
            parse_points(bad)


def test_file_provider_formats(tmp_path, view):
    tag = FileProvider(_write(tmp_path, "tag.json", {"grasp": "<point>[[123, 45]]</point>"}))
    (p,) = tag.propose(view, ["grasp"])
    assert np.allclose(p.uv, [123, 45]) and np.allclose(p.point, lift([123, 45], view)) and p.quat is None
    plain = FileProvider(_write(tmp_path, "plain.json", {"points": {"grasp": [123, 45], "rim": [[10, 20], [300, 400]]}}))
    a, b = plain.propose(view, ["grasp", "rim"])
    assert np.allclose(a.uv, [123, 45]) and np.allclose(b.uv, [10, 20])  # the first point of a list
    (b2,) = FileProvider(tmp_path / "plain.json", index=1).propose(view, ["rim"])  # 'grasp' has one point: not asked
    assert np.allclose(b2.uv, [300, 400])
    many = FileProvider(_write(tmp_path, "many.json", {"grasp": "<point>[[123, 45], [200, 300]]</point>"}))
    assert np.allclose(many.propose(view, ["grasp"])[0].uv, [123, 45])
    norm = FileProvider(_write(tmp_path, "norm.json", {"points": {"grasp": [0.5, 0.25]}, "normalized": True}))
    assert np.allclose(norm.propose(view, ["grasp"])[0].uv, [320, 120])
    r1 = FileProvider(_write(tmp_path, "r1.json", {"grasp": "<point>[[500, 250]]</point>", "scale": 1000}))
    assert np.allclose(r1.propose(view, ["grasp"])[0].uv, [320, 120])
    edge = FileProvider(_write(tmp_path, "edge.json", {"grasp": [1000, 1000], "scale": 1000}))
    assert edge.propose(view, ["grasp"])[0].uv[0] < 640  # the far edge maps into the image
    q = [0.0, 1.0, 0.0, 0.0]
    ori = FileProvider(_write(tmp_path, "ori.json", {"points": {"grasp": [123, 45]}, "orientations": {"grasp": q}}))
    assert np.allclose(ori.propose(view, ["grasp"])[0].quat, q)


def test_file_provider_errors_name_the_file_and_key(tmp_path, view):
    cases = [
        ("broken.json", '{"grasp": [1, 2', r"broken\.json: not valid JSON"),
        ("list.json", [[1, 2]], r"list\.json: expected a JSON object"),
        ("tag.json", {"grasp": "<point>[[12, ]]</point>"}, r"tag\.json: key 'grasp': expected '<point>"),
        ("nested.json", {"points": {"lid": [1, 2, 3]}}, r"nested\.json: key 'points\.lid': expected \[x, y\]"),
        ("scale.json", {"grasp": [1, 2], "scale": -5}, r"scale\.json: key 'scale' must be a positive number"),
        ("norm.json", {"grasp": [1.5, 0.2], "normalized": True}, r"norm\.json: key 'grasp': coordinates .* outside 0\.\.1"),
        ("empty.json", {}, r"empty\.json: no keypoint answers"),
        ("extra.json", {"points": {"grasp": [1, 2]}, "grsp": [3, 4]}, r"extra\.json: unknown key\(s\) \['grsp'\]"),
    ]
    for name, data, msg in cases:
        with pytest.raises(ValueError, match=msg):
            FileProvider(_write(tmp_path, name, data))
    indexed = FileProvider(_write(tmp_path, "index.json", {"grasp": [1, 2], "rim": [[1, 2], [3, 4]]}), index=1)
    assert np.allclose(indexed.propose(view, ["rim"])[0].uv, [3, 4])
    with pytest.raises(ValueError, match=r"index\.json: key 'grasp': index 1 out of range \(1 point\(s\)\)"):
        indexed.propose(view, ["grasp"])
    with pytest.raises(ValueError, match=r"missing\.json: keypoint answer file not found"):
        FileProvider(tmp_path / "missing.json")
    ok = FileProvider(_write(tmp_path, "ok.json", {"grasp": [1, 2], "far": [700, 20]}))
    with pytest.raises(ValueError, match=r"ok\.json: no answer for keypoint 'spout'; the file answers \['far', 'grasp'\]"):
        ok.propose(view, ["spout"])
    with pytest.raises(ValueError, match=r"ok\.json: key 'far': keypoint prior: pixel \(700\.0, 20\.0\) lies outside "
                                         r"the 640x480 image"):
        ok.propose(view, ["far"])


# ------------------------------------------------------------------------------ attention space


def test_prior_to_attention_space():
    p = KeypointProposal("grasp", np.array([10.0, 20.0]), np.array([0.1, 0.2, 0.3]), np.array([0.0, 1.0, 0.0, 0.0]))
    mu, cov = prior_to_attention_space(p, 0.02)
    assert np.allclose(mu, [0.1, 0.2, 0.3]) and np.allclose(cov, np.diag([4e-4] * 3))
    mu, cov = prior_to_attention_space([0.0, 0.0, 0.5], [0.01, 0.02, 0.03])
    assert np.allclose(mu, [0, 0, 0.5]) and np.allclose(cov, np.diag([1e-4, 4e-4, 9e-4]))
    mu6, cov6 = prior_to_attention_pose(p, 0.02, 0.1)
    assert mu6.shape == (6,) and cov6.shape == (6, 6)
    assert np.allclose(mu6[:3], p.point) and np.allclose(mu6[3:], [np.pi, 0, 0])  # 180 deg about x
    assert np.allclose(cov6, np.diag([4e-4] * 3 + [0.01] * 3))
    pos, quat = pose_from_vector(mu6)
    assert np.allclose(pos, p.point) and abs(abs(np.dot(quat, p.quat)) - 1) < 1e-9
    q = Rotation.from_euler("zy", [40, 20], degrees=True).as_quat()[[3, 0, 1, 2]]
    mu6, _ = prior_to_attention_pose([0, 0, 0], 0.01, 0.05, quat=-q)  # either sign of the quaternion
    assert np.allclose(pose_from_vector(mu6)[1], q if q[0] >= 0 else -q)
    mu3, cov3 = prior_to_attention_pose([0, 0, 0], 0.01, 0.05)  # no orientation: position only
    assert mu3.shape == (3,) and cov3.shape == (3, 3)
    for bad in (0.0, -1.0, [0.1, 0.2], np.nan):
        with pytest.raises(ValueError, match="sigma must be a positive number"):
            prior_to_attention_space(p, bad)

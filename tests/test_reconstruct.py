"""Real2sim: capture, fusion, segmentation, decomposition, articulation, mesh import, bad input."""

import json
import shutil
import time

import numpy as np
import pytest
import sapien
import torch
import trimesh

import roboseek_ms  # noqa: F401
from roboseek_ms.reconstruct.articulation import (
    ArticulationConfig,
    build_articulated_package,
    estimate_joint,
    fit_template,
    ground_truth_joint,
)
from roboseek_ms.reconstruct.build import decompose, reconstruct_capture
from roboseek_ms.reconstruct.capture import (
    CaptureConfig,
    CaptureError,
    DepthNoise,
    Frame,
    SceneObject,
    apply_depth_noise,
    library_scene,
    load_capture,
    look_at,
    render_capture,
    write_capture,
)
from roboseek_ms.reconstruct.fusion import FusionConfig, estimate_table_plane, ransac_plane, segment, tsdf_fuse, tsdf_mesh
from roboseek_ms.reconstruct.import_mesh import import_mesh
from roboseek_ms.reconstruct.metrics import joint_errors, sample_mesh, sample_parts_surface, surface_metrics
from roboseek_ms.reconstruct.package import AssetSpec, LinkSpec, link_poses, read_package, write_package
from roboseek_ms.tasks.assets import build_asset, collision_shape_count
from roboseek_ms.tasks.reach import ReachEnv

SMALL = CaptureConfig(views=16, width=480, height=360)


def _gt_parts_world(obj):
    pkg = read_package(obj["package"])
    from roboseek_ms.reconstruct.capture import link_poses

    poses = link_poses(pkg, np.asarray(obj["pose"]), obj.get("qpos"))
    return [trimesh.load(f"{pkg['root']}/{rel}", force="mesh").apply_transform(poses[lk["name"]])
            for lk in pkg["links"] for rel in lk["collision_parts"]]


@pytest.fixture(scope="module")
def scene_capture(tmp_path_factory):
    root = tmp_path_factory.mktemp("scene")
    objs = library_scene(["banana", "cup"], library_dir=root / "library")
    return render_capture(objs, root / "capture", SMALL, progress=False)


@pytest.fixture(scope="module")
def drawer_captures(tmp_path_factory):
    root = tmp_path_factory.mktemp("drawer")
    caps = []
    for tag, q in (("closed", 0.0), ("open", 0.12)):
        objs = library_scene(["drawer_cabinet"], library_dir=root / "library",
                             qpos={"drawer_cabinet": {"drawer_joint": q}})
        caps.append(render_capture(objs, root / tag, SMALL, progress=False))
    return caps


# ------------------------------------------------------------------------------------ capture


def test_capture_folder_follows_the_contract(scene_capture):
    meta = json.loads((scene_capture / "cameras.json").read_text())
    assert (meta["width"], meta["height"]) == (480, 360) and meta["depth_scale"] == 1000.0
    assert len(meta["frames"]) == 16
    import cv2

    f0 = meta["frames"][0]["id"]
    depth = cv2.imread(str(scene_capture / "frames" / f"{f0}.depth.png"), cv2.IMREAD_UNCHANGED)
    color = cv2.imread(str(scene_capture / "frames" / f"{f0}.color.png"), cv2.IMREAD_UNCHANGED)
    mask = cv2.imread(str(scene_capture / "frames" / f"{f0}.mask.png"), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16 and color.dtype == np.uint8 and mask.dtype == np.uint16
    assert set(np.unique(mask)) <= {0, 1, 2} and (mask > 0).any()
    cap = load_capture(scene_capture)
    gt = cap.ground_truth()
    # the masked pixels back-project onto the true object: OpenCV axes and cam_to_world agree
    from roboseek_ms.reconstruct.fusion import backproject

    for obj in gt["objects"]:
        parts = _gt_parts_world(obj)
        surf = np.concatenate([trimesh.sample.sample_surface(p, 3000, seed=0)[0] for p in parts])
        f = cap.frames[3]
        pts = backproject(f.depth, cap.K, f.cam_to_world, f.mask == obj["id"])
        from scipy.spatial import cKDTree

        d, _ = cKDTree(surf).query(pts)
        assert np.median(d) < 0.003, (obj["name"], np.median(d))
        assert len(gt["visible"][f"object_{obj['id']}"]) > 1000


def test_depth_noise_grows_with_square_of_depth_and_drops_grazing_and_edges():
    rng = np.random.default_rng(0)
    h, w = 120, 160
    K = np.array([[150.0, 0, w / 2], [0, 150.0, h / 2], [0, 0, 1]])
    v, u = np.mgrid[0:h, 0:w]
    ray = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
    noise = DepthNoise(dropout=0.0)
    stds = []
    for z in (0.5, 1.0):
        d = np.full((h, w), z, np.float32)
        out = apply_depth_noise(d, ray * z, noise, rng)
        core = out[10:-10, 10:-10]
        stds.append(float(core[core > 0].std()))
    assert 3.2 < stds[1] / stds[0] < 4.8, stds  # sigma ~ z^2
    assert abs(stds[0] - noise.axial_coeff * 0.25) < 0.3 * noise.axial_coeff * 0.25
    # a plane seen at 85 degrees from its normal loses its readings
    z = 0.5 + np.tan(np.radians(85)) * (u - w / 2) / K[0, 0] * 0.5
    z = np.where(z > 0.1, z, 0).astype(np.float32)
    out = apply_depth_noise(z, ray * z[..., None], noise, rng)
    assert (out > 0).mean() < 0.1
    # a step edge: the pixels along it vanish
    d = np.where(u < w // 2, 0.5, 0.8).astype(np.float32)
    out = apply_depth_noise(d, ray * d[..., None], noise, rng)
    assert (out[:, w // 2 - 1: w // 2 + 1] == 0).all() and (out[:, 20:60] > 0).all()


# ------------------------------------------------------------------------------------ fusion


def test_fusion_of_a_known_box_is_within_two_voxels(tmp_path):
    ext = np.array([0.10, 0.08, 0.06])
    box = trimesh.creation.box(extents=ext)
    box.apply_translation([0, 0, ext[2] / 2])
    spec = AssetSpec("box", "box", [LinkSpec("box", [box], [box], 0.3)])
    pkg = write_package(spec, tmp_path / "box")
    cap_dir = render_capture([SceneObject(str(pkg))], tmp_path / "cap",
                             CaptureConfig(views=12, width=320, height=240, noise=DepthNoise()), progress=False)
    cap = load_capture(cap_dir)
    cfg = FusionConfig()
    segs, plane = segment(cap, cfg)
    assert len(segs) == 1 and abs(plane.offset) < cfg.voxel_size and plane.normal[2] > 0.999
    mesh = tsdf_mesh(tsdf_fuse(cap, cfg, segs[0].masks))
    def box_distance(v):
        p = np.abs(v - [0, 0, ext[2] / 2]) - ext / 2
        return np.linalg.norm(np.maximum(p, 0), axis=1) + np.abs(np.minimum(p.max(1), 0))

    # every fused vertex (but the odd one on an edge) lies within two voxels of the box surface
    assert np.percentile(box_distance(mesh.vertices), 99) < 2 * cfg.voxel_size
    # and so does the closed reconstruction, placed back by its capture_pose
    report = reconstruct_capture(cap_dir, tmp_path / "rec", progress=False)
    data = read_package(report["objects"][0]["package"])
    vis = trimesh.load(f"{data['root']}/visual.glb", force="mesh").apply_transform(np.asarray(data["capture_pose"]))
    assert np.percentile(box_distance(vis.vertices), 99) < 2 * cfg.voxel_size
    robust_extents = np.percentile(vis.vertices, 99.5, 0) - np.percentile(vis.vertices, 0.5, 0)
    assert np.all(np.abs(robust_extents - ext) < 2 * cfg.voxel_size), robust_extents
    assert abs(vis.volume - np.prod(ext)) < 0.08 * np.prod(ext)


@pytest.mark.parametrize("masks", [True, False], ids=["instance-masks", "plane-and-clusters"])
def test_reconstructed_packages_match_the_truth_and_load(scene_capture, tmp_path, masks):
    cap = scene_capture
    if not masks:
        cap = tmp_path / "nomask"
        shutil.copytree(scene_capture, cap)
        for m in (cap / "frames").glob("*.mask.png"):
            m.unlink()
    report = reconstruct_capture(cap, tmp_path / "rec", names=["banana", "cup"], progress=False)
    assert [o["name"] for o in report["objects"]] == ["banana", "cup"]
    gt = load_capture(cap).ground_truth()
    for o, truth in zip(report["objects"], gt["objects"]):
        m = o["metrics"]
        assert m["ground_truth"] == truth["name"]
        assert m["visible_chamfer_l1_mm"] < 3.0 and m["visible_fscore_5mm"] > 0.9, (o["name"], m)
        assert m["hulls"] <= 32 and m["closed"]
        data = read_package(o["package"])
        assert data["provenance"]["kind"] == "reconstructed"
        assert data["links"][0]["mass"] == pytest.approx(m["volume_m3"] * data["density"], rel=1e-6)
        # capture_pose puts the package where the object stood
        vis = trimesh.load(f"{data['root']}/visual.glb", force="mesh").apply_transform(np.asarray(data["capture_pose"]))
        truth_pts = sample_parts_surface(_gt_parts_world(truth), 20000)
        assert np.linalg.norm(vis.bounds.mean(0)[:2] - (truth_pts.min(0) + truth_pts.max(0))[:2] / 2) < 0.005


def test_hull_count_equals_collision_shapes_after_loading(scene_capture, tmp_path):
    report = reconstruct_capture(scene_capture, tmp_path / "rec", progress=False)
    dirs = [o["package"] for o in report["objects"]]

    class Env(ReachEnv):
        def _load_scene(self, options):
            super()._load_scene(options)
            self.assets = [build_asset(self.scene, d, name=f"a{i}", initial_pose=sapien.Pose([0.4, -0.15 + 0.3 * i, 0.002]))
                           for i, d in enumerate(dirs)]

    env = Env(robot_uids="piper", obs_mode="state_dict", num_envs=1, sim_backend="physx_cpu")
    try:
        env.reset(seed=0)
        for d, a in zip(dirs, env.assets):
            assert collision_shape_count(a) == len(read_package(d)["links"][0]["collision_parts"])
        p0 = [a.pose.p[0].clone() for a in env.assets]
        for _ in range(30):
            env.step(torch.zeros(1, env.action_space.shape[0]))
        for a, p in zip(env.assets, p0):  # reconstructions rest on the table like the real things
            assert float((a.pose.p[0] - p).norm()) < 0.01
    finally:
        env.close()


def test_decomposition_is_cached_by_content(tmp_path, monkeypatch):
    monkeypatch.setenv("ROBOSEEK_CACHE", str(tmp_path))
    mesh = trimesh.creation.annulus(0.03, 0.05, 0.04)
    parts, hit = decompose(mesh)
    assert not hit and 2 <= len(parts) <= 32
    again, hit = decompose(mesh)
    assert hit and len(again) == len(parts)
    assert all(np.allclose(a.vertices, b.vertices) for a, b in zip(parts, again))


def test_flat_and_degenerate_coacd_parts_are_left_out(tmp_path, monkeypatch):
    """CoACD can return slivers (three points, or points on one plane); qhull cannot hull them in
    3-D. They have no volume and must be dropped, not crash the build (seen on a CI machine)."""
    import coacd

    box = trimesh.creation.box((0.04, 0.03, 0.02))
    sliver = (np.array([[0, 0, 0], [0.01, 0, 0], [0, 0.01, 0]], float), np.array([[0, 1, 2]]))
    flat = (np.array([[0, 0, 0], [0.02, 0, 0], [0, 0.02, 0], [0.02, 0.02, 0]], float),
            np.array([[0, 1, 2], [1, 3, 2]]))
    raw = [sliver, (np.asarray(box.vertices), np.asarray(box.faces)), flat]
    monkeypatch.setattr(coacd, "run_coacd", lambda *a, **k: raw)
    monkeypatch.setenv("ROBOSEEK_CACHE", str(tmp_path))
    parts, hit = decompose(trimesh.creation.icosphere(subdivisions=1, radius=0.02))
    assert not hit and len(parts) == 1
    assert parts[0].volume == pytest.approx(0.04 * 0.03 * 0.02, rel=1e-6)
    monkeypatch.setattr(coacd, "run_coacd", lambda *a, **k: [sliver, flat])
    with pytest.raises(ValueError, match="no convex part"):
        decompose(trimesh.creation.icosphere(subdivisions=2, radius=0.02))


# ------------------------------------------------------------------------------------ articulation


def test_two_state_prismatic_estimate(drawer_captures):
    est, _ = estimate_joint(*drawer_captures)
    err = joint_errors(est.as_dict(), ground_truth_joint(drawer_captures[1]))
    assert est.type == "prismatic" and err["axis_error_deg"] < 2.0, err
    assert abs(est.value - 0.12) < 0.005, est.value


def test_reconstruction_of_one_capture_is_the_same_on_every_run(drawer_captures):
    # open3d's parallel hash maps list the fused surface (and the down-sampled table points) in another
    # order on each run; the joint's subsample and the table's RANSAC used to follow that order
    cap = load_capture(drawer_captures[0])
    p1, p2 = estimate_table_plane(cap, FusionConfig()), estimate_table_plane(cap, FusionConfig())
    assert np.array_equal(p1.normal, p2.normal) and p1.offset == p2.offset
    m1 = tsdf_mesh(tsdf_fuse(cap, FusionConfig()))
    m2 = tsdf_mesh(tsdf_fuse(cap, FusionConfig()))
    assert np.array_equal(m1.vertices, m2.vertices) and np.array_equal(m1.faces, m2.faces)


def test_ransac_plane_finds_the_plane_whatever_the_point_order():
    rng = np.random.default_rng(3)
    n_true = np.array([0.05, -0.02, 1.0]) / np.linalg.norm([0.05, -0.02, 1.0])
    on = rng.uniform(-0.5, 0.5, (3000, 3))
    on -= np.outer(on @ n_true - 0.01, n_true)  # n.p = 0.01
    on += rng.normal(0, 0.001, on.shape)
    off = rng.uniform(-0.5, 0.5, (2000, 3))
    pts = np.concatenate([on, off])
    n, d, count = ransac_plane(pts, 0.004, 300, seed=0)
    assert abs(abs(n @ n_true) - 1) < 1e-4 and abs(abs(d) - 0.01) < 1e-3
    assert 2900 <= count <= 3300
    n2, d2, _ = ransac_plane(pts, 0.004, 300, seed=0)
    assert np.array_equal(n, n2) and d == d2
    assert ransac_plane(pts[:2], 0.004) is None


def test_template_fit_from_one_capture(drawer_captures):
    r = fit_template(drawer_captures[0], "drawer")
    err = joint_errors(r["estimate_world"], ground_truth_joint(drawer_captures[0]))
    assert err["type_correct"] and err["axis_error_deg"] < 2.0
    with pytest.raises(KeyError, match="unknown articulation template 'hatch'"):
        fit_template(drawer_captures[0], "hatch")


def test_reconstructed_drawer_opens_like_the_truth(drawer_captures, tmp_path):
    rep = build_articulated_package(*drawer_captures, tmp_path / "drawer", name="drawer")
    recon = read_package(rep["package"])
    truth = load_capture(drawer_captures[0]).ground_truth()["objects"][0]
    assert recon["joints"][0]["type"] == "prismatic"
    assert recon["joints"][0]["limits"][1] == pytest.approx(0.12, abs=0.005)
    dirs = [truth["package"], rep["package"]]

    class Env(ReachEnv):
        def _load_scene(self, options):
            super()._load_scene(options)
            self.assets = [build_asset(self.scene, d, name=f"a{i}", initial_pose=sapien.Pose([0.55, -0.3 + 0.6 * i, 0.0]))
                           for i, d in enumerate(dirs)]

    env = Env(robot_uids="piper", obs_mode="state_dict", num_envs=1, sim_backend="physx_cpu")
    try:
        env.reset(seed=0)
        for d, a in zip(dirs, env.assets):
            assert collision_shape_count(a) == sum(len(lk["collision_parts"]) for lk in read_package(d)["links"])
        moving = [env.assets[0].links_map["drawer"], env.assets[1].links_map["moving"]]
        for _ in range(50):  # the same 4 N pull along -x for 0.5 s on both
            for link in moving:
                link._objs[0].add_force_at_point([-4.0, 0, 0], link.pose.p[0].tolist())
            env.scene.step()
        q = [float(a.get_qpos()[0, 0]) for a in env.assets]
        assert q[0] > 0.03, q
        assert abs(q[0] - q[1]) < 0.01, q
    finally:
        env.close()


def test_two_state_revolute_estimate_of_a_side_hinged_door(tmp_path):
    caps = []
    for tag, q in (("closed", 0.0), ("open", 1.0)):
        objs = library_scene(["microwave"], library_dir=tmp_path / "library", qpos={"microwave": {"door_joint": q}})
        caps.append(render_capture(objs, tmp_path / tag, SMALL, progress=False))
    est, _ = estimate_joint(*caps)
    err = joint_errors(est.as_dict(), ground_truth_joint(caps[1]))
    assert est.type == "revolute" and err["axis_error_deg"] < 2.0 and err["origin_error_mm"] < 5.0, err
    assert abs(est.value - 1.0) < 0.03


@pytest.fixture(scope="module")
def oven_captures(tmp_path_factory):
    """The library oven closed and with its bottom-hinged door at 1.2 rad, as the pipeline captures it."""
    root = tmp_path_factory.mktemp("oven")
    caps = []
    for tag, q in (("closed", 0.0), ("open", 1.2)):
        objs = library_scene(["oven"], library_dir=root / "library", qpos={"oven": {"door_joint": q}})
        caps.append(render_capture(objs, root / tag, CaptureConfig(views=12, width=320, height=240), progress=False))
    return caps


def test_a_far_opened_bottom_hinged_door_hinges_at_its_bottom_edge(oven_captures):
    # opened 1.2 rad the door shows its inner face only: the registration alone turns the panel
    # over about its middle (the hinge 123 mm off, 1.94 rad the wrong way); the template's panel
    # edge puts it back within 20 mm
    est, det = estimate_joint(*oven_captures, ArticulationConfig(template="door_bottom"))
    truth = ground_truth_joint(oven_captures[1])
    err = joint_errors(est.as_dict(), truth)
    assert est.type == "revolute" and err["axis_error_deg"] < 2.0 and err["origin_error_mm"] < 20.0, err
    assert det["hinge"]["hinge_from"] == "panel edge", det["hinge"]
    assert abs(est.value - 1.2) < 0.05, est.value
    assert float(np.dot(est.axis, truth["axis"])) > 0.99  # the same turning sense: positive opens


@pytest.mark.slow
def test_reconstructed_oven_door_rests_shut_like_the_truth(oven_captures, tmp_path):
    rep = build_articulated_package(*oven_captures, tmp_path / "oven", name="oven",
                                    cfg=ArticulationConfig(template="door_bottom"), progress=False)
    recon = read_package(rep["package"])
    assert recon["joints"][0]["limits"] == pytest.approx([0.0, np.pi / 2])
    truth = load_capture(oven_captures[0]).ground_truth()["objects"][0]
    # the handle (a reconstruction's moving_front), the cavity's inside and the carcass's size
    # where the library's are, the door shut
    lib = read_package(truth["package"])
    t_poses = link_poses(lib, np.asarray(truth["pose"]), {})
    r_poses = link_poses(recon, np.asarray(recon["capture_pose"]), {})
    for lib_name, rec_name, tol in (("handle", "moving_front", 0.02), ("inside", "inside", 0.03)):
        kt, kr = lib["keypoints"][lib_name], recon["keypoints"][rec_name]
        pt = t_poses[kt["link"]][:3, :3] @ kt["position"] + t_poses[kt["link"]][:3, 3]
        pr = r_poses[kr["link"]][:3, :3] @ kr["position"] + r_poses[kr["link"]][:3, 3]
        assert np.linalg.norm(pt - pr) < tol, (lib_name, pt, pr)
    assert np.allclose(recon["size"], lib["size"], atol=0.03), (recon["size"], lib["size"])
    dirs = [truth["package"], rep["package"]]

    class Env(ReachEnv):
        def _load_scene(self, options):
            super()._load_scene(options)
            self.assets = [build_asset(self.scene, d, name=f"a{i}", initial_pose=sapien.Pose([0.55, -0.4 + 0.8 * i, 0.0]))
                           for i, d in enumerate(dirs)]

    env = Env(robot_uids="piper", obs_mode="state_dict", num_envs=1, sim_backend="physx_cpu")
    try:
        env.reset(seed=0)
        for _ in range(100):  # 1 s untouched: the door's weight must not open it
            env.scene.step()
        q = [float(a.get_qpos()[0, 0]) for a in env.assets]
        assert max(abs(x) for x in q) < 0.01, q
    finally:
        env.close()


# ------------------------------------------------------------------------------------ import


def test_external_mesh_is_scaled_and_placed_by_depth(scene_capture, tmp_path):
    truth = load_capture(scene_capture).ground_truth()["objects"][0]  # the banana
    gen = trimesh.load(f"{truth['package']}/visual.glb", force="mesh")
    gen.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))  # y up, like generators
    gen.apply_scale(6.0)
    gen.apply_translation([2.0, -1.0, 0.5])
    gen.export(tmp_path / "generated.glb")
    rep = import_mesh(tmp_path / "generated.glb", scene_capture, tmp_path / "banana", segment_id=truth["id"])
    assert rep["metrics"]["alignment"]["scale"] == pytest.approx(1 / 6.0, rel=0.05)
    data = read_package(rep["package"])
    vis = trimesh.load(f"{data['root']}/visual.glb", force="mesh").apply_transform(np.asarray(data["capture_pose"]))
    m = surface_metrics(sample_mesh(vis)[0], sample_parts_surface(_gt_parts_world(truth)))
    assert m["chamfer_l1_mm"] < 4.0, m
    flat = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], [[0, 1, 2], [1, 3, 2], [0, 2, 1], [1, 2, 3]])
    flat.export(tmp_path / "flat.ply")
    with pytest.raises(ValueError, match="flat.ply: degenerate mesh"):
        import_mesh(tmp_path / "flat.ply", scene_capture, tmp_path / "flat")
    assert not (tmp_path / "flat").exists()


# ------------------------------------------------------------------------------------ bad input


def _copy(src, dst):
    shutil.copytree(src, dst)
    return dst


def test_bad_captures_get_errors_naming_file_and_field(scene_capture, tmp_path):
    import cv2

    bad = _copy(scene_capture, tmp_path / "bad")
    meta = bad / "cameras.json"
    good = json.loads(meta.read_text())
    with pytest.raises(CaptureError, match="cameras.json: missing"):
        load_capture(tmp_path)
    meta.write_text("{oops")
    with pytest.raises(CaptureError, match="cameras.json: not valid JSON"):
        load_capture(bad)
    meta.write_text(json.dumps({k: v for k, v in good.items() if k != "intrinsics"}))
    with pytest.raises(CaptureError, match="field 'intrinsics' missing"):
        load_capture(bad)
    meta.write_text(json.dumps({**good, "depth_scale": 0}))
    with pytest.raises(CaptureError, match="field 'depth_scale' must be > 0"):
        load_capture(bad)
    meta.write_text(json.dumps(good))
    f0 = good["frames"][0]["id"]
    cv2.imwrite(str(bad / "frames" / f"{f0}.color.png"), np.zeros((100, 120, 3), np.uint8))
    with pytest.raises(CaptureError, match=rf"{f0}.color.png: size 120x100 differs from cameras.json width x height 480x360"):
        load_capture(bad)
    shutil.copy(scene_capture / "frames" / f"{f0}.color.png", bad / "frames" / f"{f0}.color.png")
    cv2.imwrite(str(bad / "frames" / f"{f0}.depth.png"), np.zeros((360, 480), np.uint16))
    with pytest.raises(CaptureError, match=rf"{f0}.depth.png: all zero"):
        load_capture(bad)
    cv2.imwrite(str(bad / "frames" / f"{f0}.depth.png"), np.zeros((360, 480), np.uint8))
    with pytest.raises(CaptureError, match="must be uint16"):
        load_capture(bad)
    out = tmp_path / "never"
    with pytest.raises(CaptureError):
        reconstruct_capture(bad, out, progress=False)
    assert not out.exists()


def _edit_cameras(cap, **fields):
    meta = json.loads((cap / "cameras.json").read_text())
    meta.update(fields)
    (cap / "cameras.json").write_text(json.dumps(meta))
    return meta


def test_an_off_image_principal_point_is_refused_at_once(scene_capture, tmp_path):
    import tracemalloc

    bad = _copy(scene_capture, tmp_path / "bad")
    K = json.loads((bad / "cameras.json").read_text())["intrinsics"]
    K[0][2] = -79.5
    _edit_cameras(bad, intrinsics=K)
    tracemalloc.start()
    t = time.time()
    with pytest.raises(CaptureError, match=r"cameras.json: field 'intrinsics': the principal point cx = "
                                           r"intrinsics\[0\]\[2\] is -79.5, outside the image \[-0.5, 479.5\]"):
        reconstruct_capture(bad, tmp_path / "out", progress=False)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert time.time() - t < 1.0 and peak < 50e6, (time.time() - t, peak)
    assert not (tmp_path / "out").exists()
    K[0][2], K[1][2] = 239.5, 400.0
    _edit_cameras(bad, intrinsics=K)
    with pytest.raises(CaptureError, match=r"cy = intrinsics\[1\]\[2\] is 400, outside the image \[-0.5, 359.5\]"):
        load_capture(bad)


def test_a_capture_beyond_the_memory_budget_is_refused_before_reading_it(scene_capture, tmp_path):
    bad = _copy(scene_capture, tmp_path / "bad")
    meta = _edit_cameras(bad, width=8000, height=6000)
    _edit_cameras(bad, frames=meta["frames"] * 4)
    t = time.time()
    with pytest.raises(CaptureError, match=r"64 frames of 8000x6000 would take about 45.8 GiB to reconstruct, beyond the "
                                           r"budget of 8 GiB"):
        load_capture(bad)
    assert time.time() - t < 1.0


def test_a_wrong_depth_scale_is_named(scene_capture, tmp_path):
    bad = _copy(scene_capture, tmp_path / "bad")
    _edit_cameras(bad, depth_scale=1.0)  # millimetres read as metres
    with pytest.raises(CaptureError, match=r"depth.png: median reading .* m is outside \[0.05, 10.0\] m; is .*cameras.json "
                                           r"field 'depth_scale' \(1.0 units per metre\) right\?"):
        load_capture(bad)


@pytest.mark.parametrize("ground_truth", [True, False], ids=["synthetic", "real-camera"])
def test_a_mask_that_marks_the_table_is_refused_before_fusion(scene_capture, tmp_path, ground_truth):
    import cv2

    bad = _copy(scene_capture, tmp_path / "bad")
    if not ground_truth:
        shutil.rmtree(bad / "ground_truth")
    for m in (bad / "frames").glob("*.mask.png"):
        mask = cv2.imread(str(m), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(m), np.where(mask == 0, 1, 2).astype(np.uint16))  # "object 1" is the table
    t = time.time()
    with pytest.raises(CaptureError, match=r"object 1 spans .* m, beyond FusionConfig.max_object_size = 0.75 m: does "
                                           r"its mask mark the table"):
        reconstruct_capture(bad, tmp_path / "out", progress=False)
    assert time.time() - t < 20, "refused only after fusion"
    assert not (tmp_path / "out").exists()


def test_empty_and_partial_masks_are_refused(scene_capture, tmp_path):
    import cv2

    bad = _copy(scene_capture, tmp_path / "bad")
    masks = sorted((bad / "frames").glob("*.mask.png"))
    masks[0].unlink()
    with pytest.raises(CaptureError, match=r"masks for some frames only \(none for \['000'\]\)"):
        load_capture(bad)
    for m in masks[1:]:
        cv2.imwrite(str(m), np.zeros((360, 480), np.uint16))
    cv2.imwrite(str(masks[0]), np.zeros((360, 480), np.uint16))
    with pytest.raises(CaptureError, match="every <id>.mask.png is all zero"):
        load_capture(bad)


def test_too_few_object_points_name_min_object_points(scene_capture, tmp_path):
    import cv2

    bad = _copy(scene_capture, tmp_path / "bad")
    meta = json.loads((bad / "cameras.json").read_text())
    _edit_cameras(bad, frames=meta["frames"][:1])  # one view, and only a corner of each object in it
    m = bad / "frames" / f"{meta['frames'][0]['id']}.mask.png"
    mask = cv2.imread(str(m), cv2.IMREAD_UNCHANGED)
    keep = np.zeros_like(mask)
    for i in (1, 2):
        v, u = np.nonzero(mask == i)
        keep[v[:120], u[:120]] = i
    cv2.imwrite(str(m), keep)
    with pytest.raises(CaptureError, match=r"no masked object has FusionConfig.min_object_points = 200 depth points "
                                           r"\(points per mask id, every 2nd pixel, over 1 views: \{1: \d+, 2: \d+\}\)"):
        reconstruct_capture(bad, tmp_path / "out", progress=False)


def test_the_volume_metric_holds_its_memory_for_a_table_sized_solid(tmp_path):
    """A 0.6 m slab against a banana's parts: 13 GB and 150 s before the grid went in blocks,
    77 MB and 2 s after (measured)."""
    import tracemalloc

    from roboseek_ms.reconstruct.metrics import volume_overlap
    from roboseek_ms.reconstruct.objects import write_library

    pkg = read_package(write_library(tmp_path, categories=["banana"])["banana"])
    parts = [trimesh.load(f"{pkg['root']}/{rel}", force="mesh") for rel in pkg["links"][0]["collision_parts"]]
    tracemalloc.start()
    same = volume_overlap(trimesh.util.concatenate(parts).convex_hull, parts)
    slab = volume_overlap(trimesh.creation.box((0.6, 0.6, 0.03)), parts)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 300e6, peak
    assert same["volume_iou"] > 0.99 and slab["volume_iou"] < 0.01 and slab["volume_pitch_m"] == 0.002


def test_a_capture_of_an_empty_table_says_so(tmp_path):
    h, w = 120, 160
    K = np.array([[140.0, 0, w / 2], [0, 140.0, h / 2], [0, 0, 1]])
    frames = []
    for i, eye in enumerate([[-0.5, 0, 0.5], [0, -0.5, 0.5], [0.5, 0.1, 0.5], [0.1, 0.5, 0.6]]):
        T = look_at(eye, [0, 0, 0])
        v, u = np.mgrid[0:h, 0:w]
        ray = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((h, w))], -1) @ T[:3, :3].T
        t = -T[2, 3] / ray[..., 2]  # where the ray meets z = 0
        frames.append(Frame(f"{i:03d}", np.full((h, w, 3), 128, np.uint8), np.where(t > 0, t, 0).astype(np.float32), T))
    cap = write_capture(tmp_path / "empty", K, frames)
    with pytest.raises(CaptureError, match="no object above the table plane"):
        reconstruct_capture(cap, tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()


def test_capture_into_an_existing_folder_is_refused_without_overwrite(tmp_path, capsys):
    from roboseek_ms.cli import main

    out = tmp_path / "cap"
    out.mkdir()
    (out / "cameras.json").write_text("a real capture")
    t = time.time()
    assert main(["capture", "--objects", "bread", "--out", str(out), "--views", "3"]) == 2
    assert time.time() - t < 5, "refused only after rendering"
    assert f"capture folder {out} exists (pass --overwrite" in capsys.readouterr().err
    assert (out / "cameras.json").read_text() == "a real capture" and sorted(p.name for p in tmp_path.iterdir()) == ["cap"]
    with pytest.raises(FileExistsError, match="pass --overwrite"):
        render_capture(library_scene(["bread"], library_dir=tmp_path / "lib"), out, SMALL, progress=False)
    assert (out / "cameras.json").read_text() == "a real capture"


def test_a_package_set_is_complete_only_when_all_of_it_is_written(scene_capture, tmp_path, capsys):
    from roboseek_ms.cli import main

    out = tmp_path / "rec"

    class Killed(Exception):
        pass

    def killed(report):  # the run dies after its first package
        raise Killed

    with pytest.raises(Killed):
        reconstruct_capture(scene_capture, out, names=["banana", "cup"], progress=False, on_object=killed)
    rep = json.loads((out / "reconstruction.json").read_text())
    assert rep["complete"] is False and [o["name"] for o in rep["objects"]] == ["banana"]
    assert rep["packages_expected"] == ["banana", "cup"] and not (out / "cup").exists()
    mtime = (out / "banana" / "asset.json").stat().st_mtime_ns
    with pytest.raises(FileExistsError, match="banana"):
        reconstruct_capture(scene_capture, out, names=["banana", "cup"], progress=False)
    assert main(["reconstruct", str(scene_capture), "--out", str(out), "--names", "banana", "cup"]) == 2
    assert "pass --overwrite" in capsys.readouterr().err
    assert (out / "banana" / "asset.json").stat().st_mtime_ns == mtime
    assert sorted(p.name for p in out.iterdir()) == ["banana", "reconstruction.json"]


def test_cli_capture_reconstruct_preview(tmp_path):
    from roboseek_ms.cli import main

    cap = tmp_path / "cap"
    assert main(["capture", "--objects", "bread", "--out", str(cap), "--views", "10", "--width", "320",
                 "--height", "240"]) == 0
    rep = tmp_path / "r.json"
    png = tmp_path / "p.png"
    assert main(["reconstruct", str(cap), "--out", str(tmp_path / "rec"), "--report", str(rep),
                 "--preview", str(png), "--names", "bread"]) == 0
    data = json.loads(rep.read_text())
    assert data["objects"][0]["name"] == "bread" and "visible_chamfer_l1_mm" in data["objects"][0]["metrics"]
    assert data["complete"] is True and json.loads((tmp_path / "rec" / "reconstruction.json").read_text())["complete"]
    import cv2

    img = cv2.imread(str(png))
    assert img is not None and img.shape[1] == 2 * 480  # reconstruction | ground truth
    assert main(["capture", "--objects", "bread", "--qpos", "bread.nojoint", "--out", str(tmp_path / "x")]) == 2
    assert not (tmp_path / "x").exists()

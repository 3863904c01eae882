"""Asset packages: the library's ground truth written, validated and loaded into ManiSkill."""

import json
import shutil

import numpy as np
import pytest
import sapien
import torch
import trimesh

import roboseek_ms  # noqa: F401
from roboseek_ms.reconstruct.objects import LIBRARY, granular_positions, make_object, write_library
from roboseek_ms.reconstruct.package import AssetPackageError, read_package, write_package
from roboseek_ms.tasks.assets import build_asset, collision_shape_count
from roboseek_ms.tasks.reach import ReachEnv

# the tabletop clear of the robot (the table spans x -0.35..0.95, y -0.8..0.8; the Piper's
# fingers hang at about x 0.25, z 0.12..0.16 in its rest pose)
FREE_X, FREE_Y, GAP = (0.34, 0.93), (-0.78, 0.78), 0.04
PER_ENV = 8


class AssetDropEnv(ReachEnv):
    """Reach's tabletop with asset packages placed in front of the robot."""

    package_dirs: list = []
    poses: list = []

    def _load_scene(self, options):
        super()._load_scene(options)
        self.assets = [build_asset(self.scene, p, name=f"asset_{i}", initial_pose=pose)
                       for i, (p, pose) in enumerate(zip(self.package_dirs, self.poses))]

    def _initialize_episode(self, env_idx, options):
        super()._initialize_episode(env_idx, options)


def footprint(path):
    """(lo, hi) in x, y of a package's collision parts, its joints at zero (child links one level deep)."""
    data = read_package(path)
    offset = {j["child"]: np.asarray(j["origin"]["xyz"][:2], dtype=float) for j in data.get("joints", [])}
    bounds = np.concatenate([trimesh.load(path / rel, force="mesh").bounds[:, :2] + offset.get(lk["name"], 0.0)
                             for lk in data["links"] for rel in lk["collision_parts"]])
    return bounds.min(0), bounds.max(0)


def layout(dirs, per_env=PER_ENV):
    """Shelf-pack packages on the free tabletop, each footprint GAP from the next: rows along y,
    rows after each other along x; a new batch (one env) when the table is full or holds
    ``per_env``. Returns [[(package_dir, pose), ...], ...]."""
    batches, batch = [], []
    x, y, depth = FREE_X[0], FREE_Y[0], 0.0
    for p in dirs:
        lo, hi = footprint(p)
        size = hi - lo
        assert size[0] <= FREE_X[1] - FREE_X[0] and size[1] <= FREE_Y[1] - FREE_Y[0], (p.name, size)
        if y + size[1] > FREE_Y[1]:  # the row is full
            x, y, depth = x + depth + GAP, FREE_Y[0], 0.0
        if x + size[0] > FREE_X[1] or len(batch) == per_env:  # the table is full
            batches.append(batch)
            batch, x, y, depth = [], FREE_X[0], FREE_Y[0], 0.0
        batch.append((p, sapien.Pose([float(x - lo[0]), float(y - lo[1]), 0.002])))
        y, depth = y + size[1] + GAP, max(depth, size[0])
    return batches + [batch] if batch else batches


def make_drop_env(dirs, poses=None):
    dirs = list(dirs)
    if poses is None:
        (placed,) = layout(dirs)
        poses = [pose for _, pose in placed]
    AssetDropEnv.package_dirs, AssetDropEnv.poses = dirs, list(poses)
    return AssetDropEnv(robot_uids="piper", obs_mode="state_dict", num_envs=1, sim_backend="physx_cpu")


def batch_envs(dirs):
    for batch in layout(dirs):
        yield [p for p, _ in batch], make_drop_env(*zip(*batch))


def settle(env, steps=40):  # 40 control steps: 2 s
    zero = torch.zeros(1, env.action_space.shape[0])
    for _ in range(steps):
        env.step(zero)


@pytest.fixture(scope="module")
def library(tmp_path_factory):
    return write_library(tmp_path_factory.mktemp("library"))


def test_every_package_validates_and_lists_its_parts(library):
    for category, path in library.items():
        data = read_package(path)
        assert data["provenance"]["kind"] == "procedural"
        assert data["category"] == category and data["units"] == "m"
        assert data["keypoints"], category
        for link in data["links"]:
            assert link["collision_parts"] and link["mass"] > 0
            assert (path / link["visual"]).exists()


def test_library_parts_are_solid_convex_hulls():
    for category in LIBRARY:
        spec = make_object(category, 3)
        parts = [p for lk in spec.links for p in lk.parts]
        assert len(parts) <= 40, (category, len(parts))
        for p in parts:
            assert len(p.faces) >= 4 and p.volume > 0 and p.is_convex, category
        assert abs(min(p.bounds[0, 2] for p in spec.links[0].parts)) < 1e-9, f"{category} does not stand on z = 0"


def test_layout_keeps_objects_apart_on_the_table(library):
    batches = layout(library.values())
    assert sum(map(len, batches)) == len(library) and all(len(b) <= PER_ENV for b in batches)
    for batch in batches:
        boxes = [(lo + pose.p[:2], hi + pose.p[:2]) for p, pose in batch for lo, hi in [footprint(p)]]
        for i, (lo, hi) in enumerate(boxes):
            eps = 1e-6  # poses are float32
            assert FREE_X[0] - eps <= lo[0] and hi[0] <= FREE_X[1] + eps
            assert FREE_Y[0] - eps <= lo[1] and hi[1] <= FREE_Y[1] + eps
            for lo2, hi2 in boxes[:i]:
                assert np.any(lo > hi2 + GAP / 2) or np.any(lo2 > hi + GAP / 2), "footprints too close"


def test_collision_shapes_equal_convex_parts_after_loading(library):
    for dirs, env in batch_envs(library.values()):
        try:
            env.reset(seed=0)
            for path, entity in zip(dirs, env.assets):
                data = read_package(path)
                parts = sum(len(lk["collision_parts"]) for lk in data["links"])
                assert collision_shape_count(entity) == parts, path.name
        finally:
            env.close()


def test_single_objects_rest_stably_on_the_table(library):
    singles = [p for c, p in library.items() if len(read_package(p)["links"]) == 1]
    for dirs, env in batch_envs(singles):
        try:
            env.reset(seed=0)
            start = [a.pose.p[0].clone() for a in env.assets]
            settle(env)
            for path, a, p0 in zip(dirs, env.assets, start):
                p1 = a.pose.p[0]
                assert float((p1 - p0)[:2].norm()) < 0.01, (path.name, p0, p1)
                assert abs(float(p1[2] - p0[2])) < 0.01, (path.name, p0, p1)
                assert float(a.linear_velocity[0].norm()) < 0.01, path.name
        finally:
            env.close()


def test_drawer_opens_under_a_pull_within_its_limits(library):
    env = make_drop_env([library["drawer_cabinet"]], [sapien.Pose([0.35, -0.3, 0.002])])
    try:
        env.reset(seed=0)
        art = env.assets[0]
        drawer = art.links_map["drawer"]
        lo, hi = read_package(library["drawer_cabinet"])["joints"][0]["limits"]
        zero = torch.zeros(1, env.action_space.shape[0])
        assert abs(float(art.get_qpos()[0, 0])) < 1e-3
        for _ in range(30):
            for _ in range(5):  # sim substeps per control step: the force is cleared every step
                drawer._objs[0].add_force_at_point([-20.0, 0, 0], drawer.pose.p[0].tolist())
                env.scene.step()
        q = float(art.get_qpos()[0, 0])
        assert 0.05 < q <= hi + 1e-3, q
        for _ in range(40):
            env.step(zero)
        assert abs(float(art.get_qpos()[0, 0]) - q) < 0.02, "the drawer keeps sliding without a pull"
    finally:
        env.close()


@pytest.mark.parametrize("category, hinge_axis", [("oven", [0, 1, 0]), ("microwave", [0, 0, 1])])
def test_doors_open_under_a_pull_within_their_limits(library, category, hinge_axis):
    pkg = read_package(library[category])
    (joint,) = pkg["joints"]
    lo, hi = joint["limits"]
    D, W, H = pkg["size"]
    assert joint["type"] == "revolute" and lo == 0.0 and 1.5 < hi < 2.0
    # oven: hinged at the bottom, along y; microwave: at a side, along z
    assert abs(abs(np.dot(joint["axis"], hinge_axis)) - 1.0) < 1e-9, joint["axis"]
    origin = np.asarray(joint["origin"]["xyz"])
    assert abs(origin[0] + D / 2) < 1e-9, "the hinge is not on the front (-x) edge"
    if category == "oven":
        assert origin[2] < 0.25 * H
    else:
        assert abs(origin[1]) > 0.4 * W
    kp = pkg["keypoints"]["handle"]
    assert kp["link"] == joint["child"]
    env = make_drop_env([library[category]], [sapien.Pose([0.72, 0.0, 0.002])])
    try:
        env.reset(seed=0)
        art = env.assets[0]
        door = art.links_map[joint["child"]]

        def handle():
            return door.pose.sp * sapien.Pose(kp["position"])

        closed = handle().p
        settle(env, 10)
        assert abs(float(art.get_qpos()[0, 0])) < 1e-2, "the door does not stay shut"
        for _ in range(30):
            for _ in range(5):  # sim substeps per control step: the force is cleared every step
                h = handle()
                push = h.to_transformation_matrix()[:3, :3] @ np.array([-5.0, 0, 0])  # along the door's outward normal
                door._objs[0].add_force_at_point(push.tolist(), h.p.tolist())
                env.scene.step()
        q = float(art.get_qpos()[0, 0])
        assert 0.5 < q <= hi + 0.02, q
        assert handle().p[0] < closed[0] - 0.1, "the door does not swing toward -x"
        settle(env)
        q = float(art.get_qpos()[0, 0])
        assert lo - 0.02 <= q <= hi + 0.02, q
    finally:
        env.close()


def test_pan_lid_rests_on_the_pan(library):
    h = read_package(library["pan"])["keypoints"]["rim"]["position"][2]
    poses = [sapien.Pose([0.6, 0.0, 0.002]), sapien.Pose([0.6, 0.0, 0.002 + h + 0.005])]
    env = make_drop_env([library["pan"], library["pan_lid"]], poses)
    try:
        env.reset(seed=0)
        settle(env)
        pan, lid = env.assets
        off = lid.pose.p[0] - pan.pose.p[0]
        assert float(off[:2].norm()) < 0.01, off
        lip_h = read_package(library["pan_lid"])["lip_height"]
        assert abs(float(off[2]) - (h - lip_h)) < 0.01, off  # its disc on the rim, its lip inside
        assert float(lid.linear_velocity[0].norm()) < 0.01
    finally:
        env.close()


@pytest.mark.parametrize("seed", range(20))
def test_the_cup_grasp_closes_level_across_a_diameter_within_the_2f85_stroke(seed):
    """The library fix for Pour Milk (tasks.md, 4.3): the cup's ``grasp`` closes the fingers across
    its diameter (the TCP's y level, its approach level), and the cup's outer diameter leaves the
    2F-85's 85 mm stroke at least 10 mm to spare (the seed-0 cup was 82 mm across)."""
    from roboseek_ms.agents.facts import ROBOTIQ_2F85_STROKE
    from roboseek_ms.utils.geometry import quat_to_matrix

    spec = make_object("cup", seed)
    kp = spec.keypoints["grasp"]
    R = quat_to_matrix(torch.tensor([kp["orientation"]], dtype=torch.float64))[0]
    closing, approach = R[:, 1], R[:, 2]
    assert abs(float(closing[2])) < 1e-9, f"seed {seed}: the fingers close along {closing.tolist()}, not level"
    assert abs(float(approach[2])) < 1e-9, f"seed {seed}: the approach {approach.tolist()} is not level"
    verts = np.concatenate([m.vertices for lk in spec.links for m in lk.parts])
    width = float(2 * np.linalg.norm(verts[:, :2], axis=1).max())
    assert width <= ROBOTIQ_2F85_STROKE - 0.010, f"seed {seed}: the cup is {width * 1e3:.1f} mm across"
    assert kp["position"][2] < spec.keypoints["rim"]["position"][2]


@pytest.mark.parametrize("seed", range(20))
def test_the_brush_grasp_closes_across_a_raised_handle_with_the_gen3_pads_clear_of_the_table(seed):
    """The library fix for Barbecue (tasks.md, 4.5): the Gen3's 2F-85 pads are 38 mm long and
    centred on the TCP, so a top-down grasp of the old brush's handle, 8 mm thick and lying flat,
    stopped 19 mm up with the pads on the table. The handle now rises behind the ferrule: at the
    ``grasp`` the fingers close level across it (the TCP's y level and across the brush), the
    handle spans the TCP's height, its width leaves the 85 mm stroke at least 10 mm to spare
    everywhere under the pads, the pads end at least 5 mm over the table, and the grasp lies within
    1.5 cm of the centre of mass (held at the handle's far end the brush turned in the hand)."""
    import trimesh

    from roboseek_ms.agents.facts import ROBOTIQ_2F85_PAD_SIZE, ROBOTIQ_2F85_STROKE
    from roboseek_ms.utils.geometry import quat_to_matrix

    spec = make_object("basting_brush", seed)
    kp = spec.keypoints["grasp"]
    gx, gy, gz = kp["position"]
    R = quat_to_matrix(torch.tensor([kp["orientation"]], dtype=torch.float64))[0]
    closing, approach = R[:, 1], R[:, 2]
    assert abs(float(closing[2])) < 1e-9 and abs(float(closing[0])) < 1e-9, f"seed {seed}: closing {closing.tolist()}"
    assert float(approach[2]) == pytest.approx(-1.0), f"seed {seed}: the approach {approach.tolist()} is not top-down"
    pad_w, _, pad_l = ROBOTIQ_2F85_PAD_SIZE
    assert gz - pad_l / 2 >= 0.005, f"seed {seed}: the pads end {(gz - pad_l / 2) * 1e3:.1f} mm over the table"
    mesh = trimesh.util.concatenate(spec.links[0].parts)
    for x in np.linspace(gx - pad_w / 2, gx + pad_w / 2, 5):  # across the pads' width
        sec = mesh.section(plane_origin=[x, 0, 0], plane_normal=[1, 0, 0])
        assert sec is not None, f"seed {seed}: nothing under the pads at x {x:.3f}"
        v = np.asarray(sec.vertices)
        width = float(v[:, 1].max() - v[:, 1].min())
        assert 0.01 <= width <= ROBOTIQ_2F85_STROKE - 0.010, f"seed {seed}: {width * 1e3:.1f} mm across at x {x:.3f}"
        assert v[:, 2].min() > gz - pad_l / 2 and v[:, 2].max() < gz + pad_l / 2, f"seed {seed}: the pads miss it"
        assert v[:, 2].min() < gz < v[:, 2].max(), f"seed {seed}: the handle does not span the TCP's height"
    com = np.asarray(spec.links[0].com)
    assert abs(float(com[0]) - gx) <= 0.015, f"seed {seed}: the grasp lies {abs(com[0] - gx) * 1e3:.0f} mm from the COM"
    face = np.asarray(spec.extra["bristle_face"])
    assert np.allclose(face[:, 2], 0.0) and float(mesh.bounds[0, 2]) == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("seed", range(20))
def test_the_spoon_grasp_closes_across_a_raised_grip_with_the_gen3_pads_clear_of_the_table(seed):
    """The library fix for Scoop Cereal (tasks.md, 4.7): the old spoon's 2.5 mm handle lay on the
    table, where the Gen3's 38 mm pads (centred on the TCP) stop the TCP 19 mm up. The neck now
    rises behind the spoon's bowl to a level grip: at the ``grasp`` the fingers close level across
    it, top-down, the grip spans the TCP's height and is 10 mm to the stroke less 10 mm wide
    everywhere under the pads, the pads end at least 5 mm over the table, the grasp lies over the
    centre of mass (a grasp off it turns the spoon about the closing axis), and the bowl's
    ``spoon_bowl`` holds its ``scoop`` point and lies on the table."""
    import trimesh

    from roboseek_ms.agents.facts import ROBOTIQ_2F85_PAD_SIZE, ROBOTIQ_2F85_STROKE
    from roboseek_ms.utils.geometry import quat_to_matrix

    spec = make_object("spoon", seed)
    kp = spec.keypoints["grasp"]
    gx, gy, gz = kp["position"]
    R = quat_to_matrix(torch.tensor([kp["orientation"]], dtype=torch.float64))[0]
    closing, approach = R[:, 1], R[:, 2]
    assert abs(float(closing[2])) < 1e-9 and abs(float(closing[0])) < 1e-9, f"seed {seed}: closing {closing.tolist()}"
    assert float(approach[2]) == pytest.approx(-1.0), f"seed {seed}: the approach {approach.tolist()} is not top-down"
    pad_w, _, pad_l = ROBOTIQ_2F85_PAD_SIZE
    assert gz - pad_l / 2 >= 0.005, f"seed {seed}: the pads end {(gz - pad_l / 2) * 1e3:.1f} mm over the table"
    mesh = trimesh.util.concatenate(spec.links[0].parts)
    for x in np.linspace(gx - pad_w / 2, gx + pad_w / 2, 5):  # across the pads' width
        sec = mesh.section(plane_origin=[x, 0, 0], plane_normal=[1, 0, 0])
        assert sec is not None, f"seed {seed}: nothing under the pads at x {x:.3f}"
        v = np.asarray(sec.vertices)
        width = float(v[:, 1].max() - v[:, 1].min())
        assert 0.01 <= width <= ROBOTIQ_2F85_STROKE - 0.010, f"seed {seed}: {width * 1e3:.1f} mm across at x {x:.3f}"
        assert v[:, 2].min() > gz - pad_l / 2 and v[:, 2].max() < gz + pad_l / 2, f"seed {seed}: the pads miss it"
        assert v[:, 2].min() < gz < v[:, 2].max(), f"seed {seed}: the grip does not span the TCP's height"
    com = np.asarray(spec.links[0].com)
    assert abs(float(com[0]) - gx) <= 0.005, f"seed {seed}: the grasp lies {abs(com[0] - gx) * 1e3:.0f} mm from the COM"
    bowl = spec.extra["spoon_bowl"]
    c, (a, b) = np.asarray(bowl["center"]), bowl["half_axes"]
    sp = np.asarray(spec.keypoints["scoop"]["position"])
    assert ((sp[0] - c[0]) / a) ** 2 + ((sp[1] - c[1]) / b) ** 2 < 0.1 and 0.0 < sp[2] - c[2] < bowl["depth"]
    assert float(mesh.bounds[0, 2]) == pytest.approx(0.0, abs=1e-9) and abs(c[2]) < 1e-9


def test_the_cereal_bowl_is_a_wider_heavier_bowl_and_the_bowl_is_unchanged():
    """Scoop Cereal's source (its own category beside ``bowl``): 17-18 cm across, 5-5.5 cm deep,
    0.8 kg; ``bowl`` keeps its sizes and mass (Pour Milk's bowl) for every seed."""
    for seed in range(5):
        src, bowl = make_object("cereal_bowl", seed), make_object("bowl", seed)
        r, _, h = src.keypoints["rim"]["position"]
        assert 0.085 <= r <= 0.09 and 0.05 <= h <= 0.055 and src.links[0].mass == 0.8
        rng = np.random.default_rng(seed)
        r0, h0 = rng.uniform(0.07, 0.08), rng.uniform(0.05, 0.06)
        assert bowl.keypoints["rim"]["position"] == [r0, 0.0, h0] and bowl.links[0].mass == 0.3
        assert bowl.name == f"bowl_{seed}" and src.name == f"cereal_bowl_{seed}"


def test_granular_positions_do_not_overlap_and_stay_in_the_region():
    center, radius_xy, z0, r = (0.5, -0.1), 0.04, 0.01, 0.005
    pos = granular_positions(60, center, radius_xy, z0, r, seed=3)
    assert pos.shape == (60, 3)
    dist = np.linalg.norm(pos[:, None] - pos[None], axis=-1) + np.eye(60)
    assert dist.min() >= 2 * r
    assert np.all(np.linalg.norm(pos[:, :2] - center, axis=1) + r <= radius_xy + 1e-12)
    assert np.all(pos[:, 2] - r >= z0)
    assert np.array_equal(pos, granular_positions(60, center, radius_xy, z0, r, seed=3))
    with pytest.raises(ValueError, match="does not fit"):
        granular_positions(5, center, 0.004, z0, r)


def test_granular_fill_poured_into_the_bowl_stays_inside(library):
    bowl = read_package(library["bowl"])
    r_bowl, h_bowl = bowl["keypoints"]["rim"]["position"][0], bowl["keypoints"]["rim"]["position"][2]
    piece = read_package(library["cereal"])
    r = piece["granular"]["radius"]
    c = np.array([0.6, 0.0])
    # the bowl's flat floor (radius r_bowl / 2, at z 0.008) before its wall flares out
    pos = granular_positions(20, c, r_bowl / 2 - 0.004, 0.002 + 0.008, r, seed=0)
    poses = [sapien.Pose([*c, 0.002])] + [sapien.Pose((p - [0, 0, r]).tolist()) for p in pos]
    env = make_drop_env([library["bowl"]] + [library["cereal"]] * len(pos), poses)
    try:
        env.reset(seed=0)
        settle(env)
        b = env.assets[0].pose.p[0]
        for a in env.assets[1:]:
            p = a.pose.p[0] - b
            assert float(p[:2].norm()) < r_bowl and 0.0 < float(p[2]) < h_bowl, p
    finally:
        env.close()


def test_bad_packages_get_errors_naming_file_and_field(tmp_path, library):
    bad = tmp_path / "bad"
    shutil.copytree(library["banana"], bad)
    meta = bad / "asset.json"
    data = json.loads(meta.read_text())
    data["links"][0]["mass"] = -1
    meta.write_text(json.dumps(data))
    with pytest.raises(AssetPackageError, match=r"asset.json: field links\[0\].mass must be > 0, got -1"):
        read_package(bad)
    data["links"][0]["mass"] = 0.1
    data["keypoints"]["grasp"]["link"] = "stem"
    meta.write_text(json.dumps(data))
    with pytest.raises(AssetPackageError, match=r"keypoints.grasp.link is 'stem'"):
        read_package(bad)
    meta.write_text("{not json")
    with pytest.raises(AssetPackageError, match="not valid JSON"):
        read_package(bad)
    with pytest.raises(AssetPackageError, match="missing"):
        read_package(tmp_path / "nowhere")


def _set(data: dict, path: str, value) -> None:
    *head, last = path.split(".")
    for k in head:
        data = data[int(k)] if isinstance(data, list) else data[k]
    if value is _DROP:
        del data[last]
    else:
        data[last] = value


_DROP = object()


@pytest.mark.parametrize("field,value,message", [
    ("links.0.inertia", [-1e-3, 2e-3, 2e-3], r"field 'links\[0\].inertia' must be 3 positive moments"),
    ("links.0.inertia", [0.0, 1e-3, 1e-3], r"field 'links\[0\].inertia' must be 3 positive moments"),
    ("links.1.inertia", [1e-3, 1e-3, 5e-3], r"field 'links\[1\].inertia' is \[0.001, 0.001, 0.005\]: one moment exceeds"),
    ("friction.static", -0.2, r"field 'friction.static' must be a number >= 0, got -0.2"),
    ("friction.dynamic", float("nan"), r"field 'friction.dynamic' must be a number >= 0, got nan"),
    ("joints.0.damping", -5.0, r"field 'joints\[0\].damping' must be a number >= 0, got -5.0"),
    ("joints.0.friction", -0.1, r"field 'joints\[0\].friction' must be a number >= 0, got -0.1"),
    ("joints.0.axis", [0.0, 0.0, 0.0], r"field joints\[0\].axis is \[0.0, 0.0, 0.0\]: a zero axis"),
    ("joints.0.limits", [0.3, 0.1], r"field joints\[0\].limits is \[0.3, 0.1\] \(lower > upper\)"),
    ("joints.0.origin", _DROP, r"field joints\[0\].origin missing or without 'xyz'"),
])
def test_each_impossible_package_value_is_refused_by_name(tmp_path, library, field, value, message):
    bad = tmp_path / "drawer"
    shutil.copytree(library["drawer_cabinet"], bad)
    meta = bad / "asset.json"
    data = json.loads(meta.read_text())
    _set(data, field, value)
    meta.write_text(json.dumps(data))
    with pytest.raises(AssetPackageError, match=rf"{bad / 'asset.json'}: {message}"):
        read_package(bad)


def test_a_joint_axis_is_made_unit_on_loading(tmp_path, library):
    pkg = tmp_path / "drawer"
    shutil.copytree(library["drawer_cabinet"], pkg)
    data = json.loads((pkg / "asset.json").read_text())
    data["joints"][0]["axis"] = [-2.0, 0.0, 0.0]
    (pkg / "asset.json").write_text(json.dumps(data))
    assert read_package(pkg)["joints"][0]["axis"] == [-1.0, 0.0, 0.0]


@pytest.mark.parametrize("part", ["garbage", "open", "concave", "flat"])
def test_collision_parts_must_be_closed_convex_meshes(tmp_path, library, part):
    pkg = tmp_path / "banana"
    shutil.copytree(library["banana"], pkg)
    rel = read_package(pkg)["links"][0]["collision_parts"][0]
    box = trimesh.creation.box((0.02, 0.02, 0.02))
    if part == "garbage":
        (pkg / rel).write_text("this is no mesh\nv 1 2\nf 9 9 9\n")
    elif part == "open":
        trimesh.Trimesh(box.vertices, box.faces[:-2]).export(pkg / rel)
    elif part == "concave":
        trimesh.util.concatenate([box, box.copy().apply_translation([0.05, 0.05, 0])]).export(pkg / rel)
    else:
        trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], [[0, 1, 2], [1, 3, 2], [0, 2, 1], [1, 2, 3]]).export(pkg / rel)
    with pytest.raises(AssetPackageError, match=rf"{pkg / rel}: collision part of links\[0\] "):
        read_package(pkg)


def test_writing_is_atomic_and_refuses_degenerate_parts(tmp_path):
    spec = make_object("bread", 1)
    spec.links[0].parts.append(spec.links[0].parts[0].copy())
    spec.links[0].parts[-1].faces = spec.links[0].parts[-1].faces[:2]  # degenerate
    with pytest.raises(AssetPackageError, match="convex part with 2 faces"):
        write_package(spec, tmp_path / "bread")
    assert not (tmp_path / "bread").exists()
    assert not list(tmp_path.glob(".bread*")), "temporary folder left behind"
    with pytest.raises(KeyError, match="unknown object category 'teapot'"):
        make_object("teapot")
    assert set(LIBRARY) >= {"banana", "bread", "cup", "drawer_cabinet", "oven", "microwave", "spoon", "basting_brush",
                            "grill", "skewers", "pan", "pan_lid", "cereal_container", "cereal", "food", "cereal_bowl"}


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA for physx_cuda (none on this machine)")
def test_packages_load_on_the_gpu_simulator_with_one_shape_per_part(library):
    """The same builder on physx_cuda, several sub-scenes: shapes per sub-scene equal convex parts."""
    dirs = [library["banana"], library["drawer_cabinet"], library["oven"]]
    AssetDropEnv.package_dirs = dirs
    env = AssetDropEnv(robot_uids="piper", obs_mode="state_dict", num_envs=4, sim_backend="physx_cuda")
    try:
        env.reset(seed=0)
        for path, entity in zip(dirs, env.assets):
            parts = sum(len(lk["collision_parts"]) for lk in read_package(path)["links"])
            assert collision_shape_count(entity) == parts, path.name
        zero = torch.zeros(4, env.action_space.shape[0], device=env.device)
        for _ in range(20):
            env.step(zero)
        assert torch.isfinite(env.assets[0].pose.p).all()
    finally:
        env.close()


def test_a_library_package_cached_by_older_code_is_rewritten(tmp_path, monkeypatch):
    import json

    from roboseek_ms.reconstruct.objects import library_spec
    from roboseek_ms.tasks.world import library_packages

    monkeypatch.setenv("ROBOSEEK_CACHE", str(tmp_path))
    p = library_packages(["bread"])["bread"]
    meta = json.loads((p / "asset.json").read_text())
    assert meta["provenance"]["digest"] == library_spec("bread").provenance["digest"]
    stamp = (p / "asset.json").stat().st_mtime_ns
    assert library_packages(["bread"])["bread"] == p and (p / "asset.json").stat().st_mtime_ns == stamp, \
        "a current package is reused as it is"
    # the package as an older library wrote it: other keypoints, no matching digest
    meta["keypoints"]["grasp"]["position"] = [0.0, 0.0, 0.5]
    meta["provenance"]["digest"] = "0" * 16
    (p / "asset.json").write_text(json.dumps(meta))
    library_packages(["bread"])
    again = json.loads((p / "asset.json").read_text())
    assert again["provenance"]["digest"] == library_spec("bread").provenance["digest"]
    assert again["keypoints"]["grasp"]["position"] != [0.0, 0.0, 0.5]

"""Asset packages: the library's ground truth written, validated and loaded into ManiSkill."""

import json
import shutil

import pytest
import sapien
import torch

import roboseek_ms  # noqa: F401
from roboseek_ms.reconstruct.objects import LIBRARY, make_object, write_library
from roboseek_ms.reconstruct.package import AssetPackageError, read_package, write_package
from roboseek_ms.tasks.assets import build_asset, collision_shape_count
from roboseek_ms.tasks.reach import ReachEnv


class AssetDropEnv(ReachEnv):
    """Reach's tabletop with asset packages placed in front of the robot."""

    package_dirs: list = []

    def _load_scene(self, options):
        super()._load_scene(options)
        self.assets = []
        for i, p in enumerate(self.package_dirs):
            pose = sapien.Pose([0.35 + 0.25 * (i // 3), -0.3 + 0.3 * (i % 3), 0.002])
            self.assets.append(build_asset(self.scene, p, name=f"asset_{i}", initial_pose=pose))

    def _initialize_episode(self, env_idx, options):
        super()._initialize_episode(env_idx, options)


def make_drop_env(dirs):
    AssetDropEnv.package_dirs = list(dirs)
    return AssetDropEnv(robot_uids="piper", obs_mode="state_dict", num_envs=1, sim_backend="physx_cpu")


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


def test_collision_shapes_equal_convex_parts_after_loading(library):
    env = make_drop_env(library.values())
    try:
        env.reset(seed=0)
        for path, entity in zip(library.values(), env.assets):
            data = read_package(path)
            parts = sum(len(lk["collision_parts"]) for lk in data["links"])
            assert collision_shape_count(entity) == parts, path.name
    finally:
        env.close()


def test_single_objects_rest_stably_on_the_table(library):
    singles = [p for c, p in library.items() if len(read_package(p)["links"]) == 1]
    env = make_drop_env(singles)
    try:
        env.reset(seed=0)
        start = [a.pose.p[0].clone() for a in env.assets]
        zero = torch.zeros(1, env.action_space.shape[0])
        for _ in range(40):  # 2 s
            env.step(zero)
        for path, a, p0 in zip(singles, env.assets, start):
            p1 = a.pose.p[0]
            assert float((p1 - p0)[:2].norm()) < 0.01, (path.name, p0, p1)
            assert abs(float(p1[2] - p0[2])) < 0.01, (path.name, p0, p1)
            assert float(a.linear_velocity[0].norm()) < 0.01, path.name
    finally:
        env.close()


def test_drawer_opens_under_a_pull_within_its_limits(library):
    env = make_drop_env([library["drawer_cabinet"]])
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


def test_writing_is_atomic_and_refuses_degenerate_parts(tmp_path):
    spec = make_object("bread", 1)
    spec.links[0].parts.append(spec.links[0].parts[0].copy())
    spec.links[0].parts[-1].faces = spec.links[0].parts[-1].faces[:2]  # degenerate
    with pytest.raises(AssetPackageError, match="convex part with 2 faces"):
        write_package(spec, tmp_path / "bread")
    assert not (tmp_path / "bread").exists()
    assert not list(tmp_path.glob(".bread-*")), "temporary folder left behind"
    with pytest.raises(KeyError, match="unknown object category 'teapot'"):
        make_object("teapot")
    assert set(LIBRARY) >= {"banana", "bread", "cup", "drawer_cabinet"}

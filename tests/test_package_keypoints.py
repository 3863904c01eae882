"""Keypoints a reconstructed package lacks, derived by the task's rule from the package's geometry
alone (``RoboSeekTaskEnv.package_keypoints``): the sim world's ground truth and the keypoints a
method reads off its own registered reconstruction are the same rule's."""

import json
import shutil

import numpy as np
import pytest

from roboseek_ms.tasks.world import library_packages


def _as_reconstructed(names, tmp_path):
    """The library's packages stripped to what a reconstruction has: ``top`` and ``center``."""
    out = {}
    for name, src in library_packages(names).items():
        dst = tmp_path / name
        shutil.copytree(src, dst)
        meta = json.loads((dst / "asset.json").read_text())
        root = meta["links"][0]["name"]
        top = max(v["position"][2] for v in meta["keypoints"].values() if v["link"] == root)
        meta["keypoints"] = {"top": {"link": root, "position": [0.0, 0.0, top]},
                             "center": {"link": root, "position": [0.0, 0.0, 0.02]}}
        meta.pop("bristle_face", None)
        (dst / "asset.json").write_text(json.dumps(meta))
        out[name] = dst
    return out


def test_the_package_model_takes_the_tasks_derived_keypoints_over_its_own(tmp_path):
    from roboseek_ms.perception.registration import PackageModel

    d = _as_reconstructed(("banana",), tmp_path)["banana"]
    derived = lambda pkg: {"grasp": ("banana", [0.0, 0.0, 0.01], None),  # noqa: E731
                           "top": ("banana", [9.0, 9.0, 9.0], None)}
    m = PackageModel.from_package(d, n=300, derived=derived)
    plain = PackageModel.from_package(d, n=300)
    np.testing.assert_allclose(m.keypoints["grasp"], [0.0, 0.0, 0.01])
    np.testing.assert_allclose(m.keypoints["top"], [9.0, 9.0, 9.0])  # the rule's, as the sim world's ground truth
    np.testing.assert_allclose(m.keypoints["center"], plain.keypoints["center"])
    assert "grasp" not in plain.keypoints and "grasp" in m.root_keypoints


@pytest.mark.parametrize("env_id,obj,name", [("RoboSeek-Barbecue-v1", "basting_brush", "bristles"),
                                             ("RoboSeek-ScoopCereal-v1", "spoon", "scoop"),
                                             ("RoboSeek-PourFood-v1", "pan", "handle"),
                                             ("RoboSeek-PourFood-v1", "pan", "lip")])
def test_roboseek_reads_the_tasks_derived_keypoint_off_its_registered_reconstruction(tmp_path, env_id, obj, name):
    """Barbecue's tool point ``bristles`` fell back to the prior's pixel in 10 of 10 proxy-real
    trials ("package 'basting_brush' has none of the keypoints ['bristles']"): the method now
    builds its registration model with the task's rule, the sim world's."""
    from roboseek_ms.eval.methods import RoboSeekMethod
    from roboseek_ms.reconstruct.package import read_package
    from roboseek_ms.tasks.registry import task_class

    cls = task_class(env_id)
    pkgs = _as_reconstructed((obj,), tmp_path / "packages")
    att = tmp_path / "attention.json"
    att.write_text(json.dumps({"steps": {}, "packages": "packages"}))
    m = RoboSeekMethod(attention=att, reacher="ik")
    m.prepare(env_id, cls.SPEC.robots[0], [])
    assert set(m.models) == {obj}
    model = m.models[obj]
    assert name in model.keypoints, sorted(model.keypoints)
    _, want, _ = cls.package_keypoints(obj, read_package(pkgs[obj]))[name]
    np.testing.assert_allclose(model.keypoints[name], want, atol=1e-9)


@pytest.mark.parametrize("turn", [0.0, 1.1, -2.5])
def test_the_pans_handle_and_lip_are_found_on_its_surface_whichever_way_the_handle_points(turn):
    """The pan's handle used to be read at a reconstruction's ``center``, the middle of the pan.
    On the library pan's surface, turned in its frame, the rule finds the handle within 2 mm of the
    library's own ``handle`` keypoint and the lip within 5 mm of the far rim."""
    from roboseek_ms.reconstruct.package import read_package
    from roboseek_ms.tasks.kinova_gen3.pour_food import pan_handle_and_lip
    from roboseek_ms.tasks.objects import surface_points

    pkg = read_package(library_packages(("pan",))["pan"])
    c, s_ = np.cos(turn), np.sin(turn)
    R = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
    pts = surface_points(pkg, n=4096).astype(float) @ R.T
    handle, lip = pan_handle_and_lip(pts)
    want = R @ np.asarray(pkg["keypoints"]["handle"]["position"], float)
    assert np.linalg.norm(handle - want) < 0.002, (handle, want)
    rim = np.asarray(pkg["keypoints"]["rim"]["position"], float)  # the far rim, +x, at its top
    want_lip = R @ np.array([rim[0], rim[1], pts[:, 2].max()])
    assert np.linalg.norm(lip - want_lip) < 0.005, (lip, want_lip)


def _roboseek_with_library_package(tmp_path, env_id: str, robot: str, category: str):
    """roboseek prepared on ``env_id`` with an attention file whose packages folder holds the
    library's own ``category`` package (the exact geometry, as its registration model)."""
    from roboseek_ms.eval.methods import RoboSeekMethod

    shutil.copytree(library_packages((category,))[category], tmp_path / "packages" / category)
    att = tmp_path / "attention.json"
    att.write_text(json.dumps({"steps": {}, "packages": "packages"}))
    m = RoboSeekMethod(attention=att, reacher="ik")
    m.prepare(env_id, robot, [])
    return m


def test_roboseek_registers_the_piper_drawers_handle_where_the_sim_worlds_ground_truth_is(tmp_path):
    """Drawer Pick-Out's handle keypoint lies ``GRASP_DEPTH`` past the bar along the pitched
    approach; the method's registration model read the package's own point on the bar's face,
    16 mm short (the Piper's handle grasp held in 1 of 10 proxy-real trials). The model now takes
    the task's rule, which moves the package's handle by that depth."""
    from roboseek_ms.tasks.piper.drawer_pick_out import GRASP_DEPTH

    env_id = "RoboSeek-DrawerPickOut-v1"
    m = _roboseek_with_library_package(tmp_path, env_id, "piper", "drawer_cabinet")
    from roboseek_ms.perception.registration import PackageModel

    own = PackageModel.from_package(tmp_path / "packages" / "drawer_cabinet", n=300).keypoints["handle"]
    moved = m.models["drawer_cabinet"].keypoints["handle"]
    assert abs(np.linalg.norm(moved - own) - GRASP_DEPTH["handle"]) < 1e-6, (moved, own)
    assert moved[0] > own[0]  # into the bar: the handle faces the robot, the approach runs along +x


def test_roboseek_reads_the_microwaves_handle_where_the_library_worlds_ground_truth_is(tmp_path):
    """The microwave's handle keypoint is raised up the bar and lies ``GRASP_DEPTH`` past it along
    the pitched approach; the method's registration model had the package's own point, 7 mm short
    in x and 10 mm low (measured with the exact geometry, library world). Placed at the
    microwave's true pose, the model's handle is now the ground truth's."""
    from roboseek_ms.tasks.registry import make_task_env
    from roboseek_ms.utils.geometry import quat_to_matrix

    env_id = "RoboSeek-MicrowavePlacing-v1"
    m = _roboseek_with_library_package(tmp_path, env_id, "piper", "microwave")
    env = make_task_env(env_id, "piper", "library")
    try:
        env.reset(seed=3)
        u = env.unwrapped
        R = quat_to_matrix(u.microwave.pose.q)[0].numpy()
        k = R @ m.models["microwave"].keypoints["handle"] + u.microwave.pose.p[0].numpy()
        truth = u.keypoint_pose("microwave", "handle")[0][0].numpy()
    finally:
        env.close()
    np.testing.assert_allclose(k, truth, atol=1e-4)

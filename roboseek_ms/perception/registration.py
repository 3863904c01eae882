"""Registration of a reconstructed asset package into one trial's point cloud.

A pointing prior's pixel is noisy and now and then lands on the wrong part; the reconstructed
package knows the whole object. Seeded by the prior's lifted point, the package's surface is
aligned to the depth points around it (a yaw grid for the coarse pose, then point-to-plane ICP,
open3d), and the step's keypoint is read off the registered package. A keypoint refined by CEM
in the package's frame then carries into the trial with its object.

The scene's points are the view's (only the visible surface); the model's are sampled over the
package's collision surfaces, so the scene is registered *into* the model (each visible point
finds its nearest model point), and the inverse places the model in the world.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import open3d as o3d
import trimesh

from roboseek_ms.perception.camera import CameraView, PerceptionError, PerceptionFailure
from roboseek_ms.perception.geometry import view_points
from roboseek_ms.reconstruct.package import link_poses, read_package


@dataclass
class PackageModel:
    """A package's surface points [M, 3] and its keypoints {name: [3]}, in its root frame at ``qpos``."""

    name: str
    points: np.ndarray
    keypoints: dict[str, np.ndarray]
    extent: float
    """The largest horizontal distance from a keypoint to the surface (m): how far to crop."""

    @classmethod
    def from_package(cls, pkg_dir, qpos: dict | None = None, n: int = 6000, seed: int = 0) -> PackageModel:
        pkg = read_package(pkg_dir)
        poses = link_poses(pkg, None, qpos)
        meshes = []
        for link in pkg["links"]:
            T = poses[link["name"]]
            for rel in link["collision_parts"]:
                m = trimesh.load(os.path.join(pkg["root"], rel), force="mesh")
                m.apply_transform(T)
                meshes.append(m)
        mesh = trimesh.util.concatenate(meshes)
        pts, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
        kps = {}
        for name, kp in pkg.get("keypoints", {}).items():
            T = poses[kp["link"]]
            kps[name] = T[:3, :3] @ np.asarray(kp["position"], float) + T[:3, 3]
        c = np.asarray(pts)[:, :2]
        extent = max(float(np.linalg.norm(c - k[:2], axis=-1).max()) for k in kps.values()) if kps else 0.3
        return cls(pkg["name"], np.asarray(pts, dtype=float), kps, extent)

    def keypoint(self, names) -> np.ndarray:
        for n in names:
            if n in self.keypoints:
                return self.keypoints[n]
        raise PerceptionError(f"package {self.name!r} has none of the keypoints {list(names)}; it has {sorted(self.keypoints)}")


@dataclass
class Registration:
    pose: np.ndarray
    """[4, 4] the package's root frame in the world."""
    fitness: float
    """Share of the cropped scene points within the ICP distance of the registered model."""
    rmse: float
    seed_yaw: float


def _yaw(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _normal(points: np.ndarray, at: np.ndarray, radius: float) -> np.ndarray | None:
    near = points[np.linalg.norm(points - at, axis=-1) <= radius]
    if len(near) < 10:
        return None
    c = near - near.mean(0)
    return np.linalg.eigh(c.T @ c)[1][:, 0]


def coarse_yaws(model: PackageModel, scene: np.ndarray, seed_point: np.ndarray, k: np.ndarray,
                eye: np.ndarray, grid: int = 8) -> np.ndarray:
    """Yaws to start ICP from: where the surface at the keypoint faces sideways (a cabinet's
    front), the yaw that turns the model's outward normal there onto the scene's (toward the
    camera), and two beside it; elsewhere (a top face) a grid."""
    nm = _normal(model.points, k, 0.03)
    ns = _normal(scene, seed_point, 0.03)
    if nm is None or ns is None or abs(nm[2]) > 0.7 or abs(ns[2]) > 0.7:
        return np.linspace(-np.pi, np.pi, grid, endpoint=False)
    if nm @ (k - model.points.mean(0)) < 0:
        nm = -nm
    if ns @ (eye - seed_point) < 0:
        ns = -ns
    a0 = np.arctan2(ns[1], ns[0]) - np.arctan2(nm[1], nm[0])
    return np.array([a0, a0 - 0.25, a0 + 0.25])


def register(model: PackageModel, view: CameraView, seed_point: np.ndarray, keypoint_names, max_dist: float = 0.01,
             table_z: float = 0.0, min_points: int = 50, crop: float | None = None,
             exclude: np.ndarray | None = None) -> Registration:
    """The package's pose in the world from the view's depth points around ``seed_point`` (the
    prior's lifted point, taken as the keypoint ``keypoint_names``) (module docstring).
    ``exclude`` [P, 4]: spheres (centre, radius) whose points are left out (the robot's own links)."""
    pts = view_points(view)
    crop = min(model.extent + 0.03, 0.3) if crop is None else crop
    keep = (np.linalg.norm(pts[:, :2] - seed_point[:2], axis=-1) <= crop) & (pts[:, 2] > table_z + 0.003)
    if exclude is not None and len(exclude):
        d = np.linalg.norm(pts[:, None, :] - exclude[None, :, :3], axis=-1)
        keep &= ~(d <= exclude[None, :, 3]).any(-1)
    near = pts[keep]
    if len(near) < min_points:
        raise PerceptionFailure(f"registration of {model.name!r}: only {len(near)} depth points within {crop:.2f} m of "
                              f"{np.round(seed_point, 3).tolist()}")
    scene = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(near))
    scene = scene.voxel_down_sample(0.006)
    sp = np.asarray(scene.points)  # a fixed order: open3d's down-sampling lists them differently each run
    scene = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(sp[np.lexsort(sp.T[::-1])]))
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(model.points))
    target.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.02, max_nn=30))
    k = model.keypoint(keypoint_names)
    best = None
    reg = o3d.pipelines.registration
    for a in coarse_yaws(model, near, seed_point, k, view.center):
        R = _yaw(a)
        T0 = np.eye(4)  # model -> world
        T0[:3, :3], T0[:3, 3] = R, seed_point - R @ k
        init = np.linalg.inv(T0)  # scene (world) -> model
        for d in (4 * max_dist, max_dist):
            res = reg.registration_icp(scene, target, d, init, reg.TransformationEstimationPointToPlane(),
                                       reg.ICPConvergenceCriteria(max_iteration=30))
            init = res.transformation
        cand = Registration(np.linalg.inv(res.transformation), float(res.fitness), float(res.inlier_rmse), float(a))
        if best is None or (cand.fitness, -cand.rmse) > (best.fitness, -best.rmse):
            best = cand
    return best

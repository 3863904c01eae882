"""Registration of a reconstructed asset package into one trial's point cloud.

A pointing prior's pixel is noisy and now and then lands on the wrong part; the reconstructed
package knows the whole object. Seeded by the prior's lifted point, the package's surface is
aligned to the depth points around it (a yaw grid for the coarse pose, then point-to-plane ICP of
our own, deterministic), and the step's keypoint is read off the registered package. A keypoint refined by CEM
in the package's frame then carries into the trial with its object.

The scene's points are the view's (only the visible surface); the model's are sampled over the
package's collision surfaces, so the scene is registered *into* the model (each visible point
finds its nearest model point), and the inverse places the model in the world.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import trimesh

from roboseek_ms.perception.camera import CameraView, PerceptionError, PerceptionFailure, project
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
    fixture: bool = False
    """An articulated package: the scene builds it with its root link fixed (``tasks/assets.py``),
    so a registration of it holds for the rest of the episode, for the keypoints on that link."""
    root_keypoints: frozenset = frozenset()
    """The names of the keypoints on the root link (they do not move with the joints)."""
    normals: np.ndarray | None = None
    """[M, 3] outward unit normals of ``points`` (their faces', turned away from their convex part's
    centre). With them a registration pairs the view's points with the model's visible surface
    only (:func:`visible_surface`); without them (a bare point set) with all of it."""

    def surface(self):
        """(KD-tree, normals) of ``points``, built once per model: every registration of it uses them."""
        if getattr(self, "_surface", None) is None:
            from scipy.spatial import cKDTree

            tree = cKDTree(self.points)
            self._surface = (tree, surface_normals(self.points, tree) if self.normals is None else self.normals)
        return self._surface

    @classmethod
    def from_package(cls, pkg_dir, qpos: dict | None = None, n: int = 6000, seed: int = 0,
                     derived=None) -> PackageModel:
        """``derived(pkg) -> {name: (link, position, quat)}``: keypoints by the task's rule from the
        package's geometry (``RoboSeekTaskEnv.package_keypoints``), added to the package's own or
        taking their place, as the sim world's ground truth takes them."""
        pkg = read_package(pkg_dir)
        if derived is not None:
            extra = {k: {"link": v[0], "position": np.asarray(v[1], float).tolist()} for k, v in derived(pkg).items()}
            pkg = {**pkg, "keypoints": {**pkg["keypoints"], **extra}}
        poses = link_poses(pkg, None, qpos)
        meshes, centres = [], []
        for link in pkg["links"]:
            T = poses[link["name"]]
            for rel in link["collision_parts"]:
                m = trimesh.load(os.path.join(pkg["root"], rel), force="mesh")
                m.apply_transform(T)
                meshes.append(m)
                centres.append(np.repeat(np.asarray(m.vertices, float).mean(0, keepdims=True), len(m.faces), 0))
        mesh = trimesh.util.concatenate(meshes)
        pts, face = trimesh.sample.sample_surface(mesh, n, seed=seed)
        # a collision part is convex: its outward side is the one away from its centre, whatever
        # the winding of the file's faces
        nrm = np.asarray(mesh.face_normals[face], float)
        flip = ((np.asarray(pts, float) - np.concatenate(centres)[face]) * nrm).sum(-1) < 0
        nrm[flip] *= -1
        kps, root = {}, pkg["links"][0]["name"]
        for name, kp in pkg.get("keypoints", {}).items():
            T = poses[kp["link"]]
            kps[name] = T[:3, :3] @ np.asarray(kp["position"], float) + T[:3, 3]
        pts = np.asarray(pts, dtype=float)
        if "center" in kps and "center_top" not in kps:
            kps["center_top"] = center_top(pts, kps["center"])
        c = pts[:, :2]
        extent = max(float(np.linalg.norm(c - k[:2], axis=-1).max()) for k in kps.values()) if kps else 0.3
        on_root = frozenset(n for n, kp in pkg.get("keypoints", {}).items() if kp["link"] == root)
        return cls(pkg["name"], pts, kps, extent, fixture=bool(pkg.get("joints")), root_keypoints=on_root,
                   normals=nrm)

    def has_keypoint(self, names) -> bool:
        return any(n in self.keypoints for n in names)

    def keypoint_name(self, names) -> str | None:
        """The first of ``names`` the package has (None: none)."""
        return next((n for n in names if n in self.keypoints), None)

    def keypoint(self, names) -> np.ndarray:
        for n in names:
            if n in self.keypoints:
                return self.keypoints[n]
        raise PerceptionError(f"package {self.name!r} has none of the keypoints {list(names)}; it has {sorted(self.keypoints)}")


def center_top(points: np.ndarray, center: np.ndarray, radius: float = 0.01) -> np.ndarray:
    """The surface's highest point over the centre of mass (within ``radius`` of its vertical):
    the top of the object where it is thickest, what a camera above sees of its middle. A
    reconstructed package has only ``top`` (its bounds' height over the frame's origin) and
    ``center``; a task aliases a derived keypoint on an object's top face to this one
    (Barbecue's ``food_top``)."""
    near = points[np.linalg.norm(points[:, :2] - center[:2], axis=-1) <= radius]
    z = float(near[:, 2].max()) if len(near) else float(points[:, 2].max())
    return np.array([float(center[0]), float(center[1]), z])


@dataclass
class Registration:
    pose: np.ndarray
    """[4, 4] the package's root frame in the world."""
    fitness: float
    """Share of the cropped scene points within the ICP distance of the registered model."""
    rmse: float
    seed_yaw: float
    coverage: float | None = None
    """Share of the model's surface the view could see there (:func:`visible_surface`; the whole
    surface for a model without normals) that has a depth point of the crop within the ICP
    distance: the model's side of the match, which clutter in the crop (a drawer's tray around the
    banana in it) does not lower as it lowers ``fitness``."""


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
    """Yaws to start ICP from: a grid, and where the surface at the keypoint faces sideways (a
    cabinet's front) first the yaw that turns the model's outward normal there onto the scene's
    (toward the camera) and two beside it. The grid stays beside them: a prior's point 1 cm in
    front of the microwave's handle bar read the door's normal 40-55 degrees off, and all three
    converged 9 cm along the door (measured, library world, 4 of 12 noisy seeds)."""
    grid_yaws = np.linspace(-np.pi, np.pi, grid, endpoint=False)
    nm = _normal(model.points, k, 0.03)
    ns = _normal(scene, seed_point, 0.03)
    if nm is None or ns is None or abs(nm[2]) > 0.7 or abs(ns[2]) > 0.7:
        return grid_yaws
    if nm @ (k - model.points.mean(0)) < 0:
        nm = -nm
    if ns @ (eye - seed_point) < 0:
        ns = -ns
    a0 = np.arctan2(ns[1], ns[0]) - np.arctan2(nm[1], nm[0])
    return np.concatenate([[a0, a0 - 0.25, a0 + 0.25], grid_yaws])


def voxel_means(points: np.ndarray, size: float) -> np.ndarray:
    """The mean of the points in each ``size`` voxel, in a fixed order (open3d's ``voxel_down_sample``
    sums them in another order on each run, and ICP from a point cloud that differs in its last bits
    chose another yaw for the same view: measured, a banana 10 cm off on one run in two)."""
    keys = np.floor(points / size).astype(np.int64)
    uniq, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    cnt = np.bincount(inv, minlength=len(uniq)).astype(float)
    return np.stack([np.bincount(inv, points[:, i], minlength=len(uniq)) / cnt for i in range(3)], -1)


def surface_normals(points: np.ndarray, tree, radius: float = 0.02, max_nn: int = 30) -> np.ndarray:
    """Unit normals [M, 3] of a point set from its ``max_nn`` nearest neighbours within ``radius``
    (the smallest principal axis; unoriented, as point-to-plane ICP needs)."""
    d, j = tree.query(points, k=max_nn, distance_upper_bound=radius)
    ok = np.isfinite(d)
    nb = np.where(ok[..., None], points[np.minimum(j, len(points) - 1)], 0.0)
    cnt = ok.sum(1, keepdims=True).clip(min=1)
    mean = nb.sum(1) / cnt
    c = np.where(ok[..., None], nb - mean[:, None], 0.0)
    cov = np.einsum("mki,mkj->mij", c, c)
    n = np.linalg.eigh(cov)[1][:, :, 0]
    n[ok.sum(1) < 3] = (0.0, 0.0, 1.0)
    return n


def visible_surface(model: PackageModel, view: CameraView, occlusion_tol: float):
    """``mask(T)``: which of the model's points the view could see with the model placed by ``T``
    [4, 4] (world -> model): their outward normals face the camera, they project into the image,
    and they lie no more than ``occlusion_tol`` (m) behind the depth read at their pixel (a pixel
    without a reading hides nothing).

    Why: the model's surface is closed and its collision parts have inner faces, while the view
    holds the near side only. Paired with the whole surface, the view's points of a thin part (a
    drawer's handle bar, a door's panel) found the far face as often as the near one, and the
    registered model sat part of the part's thickness toward the camera: measured with the exact
    geometry (library world, no sensor error), the Piper drawer's handle 5-11 mm toward the camera
    in 4 of 4 seeds."""
    P, N = model.points, model.normals
    h, w = view.depth.shape

    def mask(T: np.ndarray) -> np.ndarray:
        R, t = T[:3, :3], T[:3, 3]
        eye = R @ view.center + t
        facing = ((eye - P) * N).sum(-1) > 0
        uv, z = project((P - t) @ R, view)  # model -> world -> pixels
        # the pixel holding uv, as pixel_index rounds it (NaN behind the camera: not inside)
        u, v = np.floor(uv[:, 0] - view.pixel_center + 0.5), np.floor(uv[:, 1] - view.pixel_center + 0.5)
        inside = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        ui, vi = np.where(inside, u, 0).astype(int), np.where(inside, v, 0).astype(int)
        d = view.depth[vi, ui]
        hidden = (d > 0) & (z > d + occlusion_tol)
        return facing & inside & ~hidden

    return mask


def icp_point_to_plane(src: np.ndarray, tgt: np.ndarray, normals: np.ndarray, tree, max_dist: float,
                       init: np.ndarray, max_iter: int = 30, tol: float = 1e-6,
                       visible=None, robust: float | None = None) -> tuple[np.ndarray, float, float]:
    """Point-to-plane ICP of ``src`` onto ``tgt`` (with ``normals``, KD-tree ``tree``) from ``init``
    [4, 4] (src -> tgt): pairs nearest within ``max_dist``, a linearised least-squares step per
    iteration, until fitness and inlier RMSE change less than ``tol``. Returns (T, fitness: the
    share of ``src`` paired, inlier RMSE) of the iteration with the highest fitness (then the lowest
    RMSE): amid clutter a step can lower the residual of its pairs while losing pairs, and Pour
    Food's lid slid 3 cm off that way. ``visible(T) -> mask`` [len(tgt)]: the target points a
    pose lets ``src`` pair with, taken anew at each iteration (:func:`visible_surface`).
    ``robust``: Cauchy weights on the point-to-plane residuals, at ``robust * max_dist``. Written
    here in place of open3d's ``registration_icp``, which gave another pose for the same inputs
    from run to run (a banana's keypoint 1 or 10 cm off)."""
    from scipy.spatial import cKDTree
    from scipy.spatial.transform import Rotation

    T = np.array(init, dtype=float)

    def pairs(T):
        q = src @ T[:3, :3].T + T[:3, 3]
        if visible is None:
            d, j = tree.query(q, distance_upper_bound=max_dist)
        else:
            idx = np.flatnonzero(visible(T))
            if len(idx) < 6:
                return q, np.zeros(len(q), int), np.zeros(len(q), bool), 0.0, 0.0
            d, jj = cKDTree(tgt[idx]).query(q, distance_upper_bound=max_dist)
            j = idx[np.minimum(jj, len(idx) - 1)]
        ok = np.isfinite(d)
        fit = float(ok.mean())
        rmse = float(np.sqrt(np.mean(d[ok] ** 2))) if ok.any() else 0.0
        return q, j, ok, fit, rmse

    q, j, ok, fit, rmse = pairs(T)
    best = (fit, -rmse, T)
    for _ in range(max_iter):
        if ok.sum() < 6:
            break
        p, t, n = q[ok], tgt[j[ok]], normals[j[ok]]
        A = np.hstack([np.cross(p, n), n])
        b = ((t - p) * n).sum(-1)
        if robust:  # Cauchy weights on the point-to-plane residual
            w = np.sqrt(1.0 / (1.0 + (b / (robust * max_dist)) ** 2))
            A, b = A * w[:, None], b * w
        x = np.linalg.lstsq(A, b, rcond=None)[0]
        D = np.eye(4)
        D[:3, :3] = Rotation.from_rotvec(x[:3]).as_matrix()
        D[:3, 3] = x[3:]
        T = D @ T
        q, j, ok, fit2, rmse2 = pairs(T)
        done = abs(fit2 - fit) < tol and abs(rmse2 - rmse) < tol
        fit, rmse = fit2, rmse2
        if (fit, -rmse) > best[:2]:
            best = (fit, -rmse, T)
        if done:
            break
    return best[2], best[0], -best[1]


def register(model: PackageModel, view: CameraView, seed_point: np.ndarray, keypoint_names, max_dist: float = 0.01,
             table_z: float = 0.0, min_points: int = 50, crop: float | None = None,
             exclude: np.ndarray | None = None, visibility: bool = True, robust: float | None = 0.3) -> Registration:
    """The package's pose in the world from the view's depth points around ``seed_point`` (the
    prior's lifted point, taken as the keypoint ``keypoint_names``) (module docstring).
    ``exclude`` [P, 4]: spheres (centre, radius) whose points are left out (the robot's own links).
    ``visibility``: pair the view's points with the model's surface the view could see at each
    ICP iteration's pose (:func:`visible_surface`; models with normals only). ``robust``: Cauchy
    weights on the residuals at this share of each stage's distance (None: plain least squares):
    the crop around Pour Food's lid holds the pan's rim, which pulled the lid 10 mm along."""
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
    scene = voxel_means(near, 0.006)
    tree, normals = model.surface()
    k = model.keypoint(keypoint_names)
    best = None
    for a in coarse_yaws(model, near, seed_point, k, view.center):
        R = _yaw(a)
        T0 = np.eye(4)  # model -> world
        T0[:3, :3], T0[:3, 3] = R, seed_point - R @ k
        init = np.linalg.inv(T0)  # scene (world) -> model
        for d in (4 * max_dist, max_dist):
            vis = None if model.normals is None or not visibility else visible_surface(model, view, 2 * d)
            init, fitness, rmse = icp_point_to_plane(scene, model.points, normals, tree, d, init, visible=vis,
                                                     robust=robust)
        res = SimpleNamespace(transformation=init, fitness=fitness, inlier_rmse=rmse)
        cand = Registration(np.linalg.inv(res.transformation), float(res.fitness), float(res.inlier_rmse), float(a))
        if best is None or (cand.fitness, -cand.rmse) > (best.fitness, -best.rmse):
            best = cand
    best.coverage = coverage(model, view, near, best.pose, max_dist)
    return best


def coverage(model: PackageModel, view: CameraView, points: np.ndarray, pose: np.ndarray, max_dist: float) -> float:
    """:attr:`Registration.coverage` of ``model`` placed by ``pose`` [4, 4] (model -> world)
    against the depth ``points`` [P, 3] (world)."""
    from scipy.spatial import cKDTree

    T = np.linalg.inv(pose)
    seen = np.ones(len(model.points), bool) if model.normals is None else visible_surface(model, view, 2 * max_dist)(T)
    if not seen.any():
        return 0.0
    world = model.points[seen] @ pose[:3, :3].T + pose[:3, 3]
    d, _ = cKDTree(points).query(world, distance_upper_bound=max_dist)
    return float(np.isfinite(d).mean())

"""External meshes (image-to-3D generators and the like) as asset packages, scaled and placed by
the capture's depth.

A generated mesh comes in its own units and axes (often y up, centred, unit size). It is aligned
to the depth points of one object of a capture by a similarity transform: every one of the 24
axis-aligned rotations, turned about the table normal in 30-degree steps, scaled so the extents
match and centred, is refined by scaled ICP (the capture's points onto the mesh surface, since
the capture sees one side only), and the pose with the smallest mean distance wins. The mesh is
then written as a package like a reconstruction: convex parts from CoACD (with its manifold
pre-processing on: generated meshes are seldom watertight), mass from the volume (the mesh's own
when it is watertight, else its convex parts'), ``capture_pose``.
"""

from __future__ import annotations

import itertools
import math
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from roboseek_ms.reconstruct.build import CoacdConfig, decompose, inertia_of
from roboseek_ms.reconstruct.capture import load_capture
from roboseek_ms.reconstruct.fusion import FusionConfig, pick_segment, seen_free
from roboseek_ms.reconstruct.package import AssetSpec, LinkSpec, write_package


def load_mesh(path: str | os.PathLike):
    import trimesh

    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such mesh file")
    if p.suffix.lower() not in (".glb", ".gltf", ".obj", ".ply", ".stl", ".off"):
        raise ValueError(f"{p}: unsupported mesh format {p.suffix!r}; use GLB, OBJ, PLY, STL or OFF")
    try:
        m = trimesh.load(p, force="mesh", process=True)
    except Exception as e:  # trimesh raises many kinds on broken files
        raise ValueError(f"{p}: cannot be read as a mesh ({e})") from e
    if len(m.faces) < 4 or m.area <= 0 or np.min(m.extents) <= 1e-9:
        raise ValueError(f"{p}: degenerate mesh ({len(m.faces)} faces, extents {np.round(m.extents, 6).tolist()})")
    if not np.all(np.isfinite(m.vertices)):
        raise ValueError(f"{p}: vertices hold NaN or inf")
    return m


def _rotations() -> list[np.ndarray]:
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1, -1), repeat=3):
            R = np.zeros((3, 3))
            for i, (j, s) in enumerate(zip(perm, signs)):
                R[i, j] = s
            if np.linalg.det(R) > 0:
                out.append(R)
    return out


def align_to_points(mesh, target: np.ndarray, up=(0.0, 0.0, 1.0), yaw_steps: int = 12, samples: int = 4000,
                    seed: int = 0, free_space=None, table=None) -> tuple[np.ndarray, dict]:
    """Similarity transform (4x4, scale in the rotation block) placing ``mesh`` on ``target``
    world points. ``free_space(points) -> bool[N]`` (what the cameras saw empty) and ``table``
    ((normal, offset) of the plane the object rests on) settle the scale. Returns (T, details)."""
    import open3d as o3d
    import trimesh
    from scipy.spatial import cKDTree
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    reg = o3d.pipelines.registration
    model, _ = trimesh.sample.sample_surface(mesh, 20000, seed=seed)
    tgt = target[rng.choice(len(target), min(samples, len(target)), replace=False)]
    t_ext = np.percentile(tgt, 99, 0) - np.percentile(tgt, 1, 0)
    t_mid = (np.percentile(tgt, 99, 0) + np.percentile(tgt, 1, 0)) / 2
    up = np.asarray(up, float) / np.linalg.norm(up)
    best = None
    for R0 in _rotations():
        for k in range(yaw_steps):
            R = Rotation.from_rotvec(up * 2 * math.pi * k / yaw_steps).as_matrix() @ R0
            pts = model @ R.T
            ext = pts.max(0) - pts.min(0)
            # the capture sees the top and sides: match the horizontal extents and the height
            s = float(np.median(t_ext / np.maximum(ext, 1e-9)))
            mid = (pts.max(0) + pts.min(0)) / 2 * s
            T = np.eye(4)
            T[:3, :3] = s * R
            T[:3, 3] = t_mid - mid
            d, _ = cKDTree(model @ T[:3, :3].T + T[:3, 3]).query(tgt)
            score = float(np.mean(d))
            if best is None or score < best[0]:
                best = (score, T)
    # refine: scaled ICP of the capture's points onto the model (the one-sided direction)
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tgt))
    placed = model @ best[1][:3, :3].T + best[1][:3, 3]
    dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(placed))
    r = None
    for dist in (0.02, 0.008, 0.004):
        r = reg.registration_icp(src, dst, dist, np.eye(4) if r is None else r.transformation,
                                 reg.TransformationEstimationPointToPoint(with_scaling=True),
                                 reg.ICPConvergenceCriteria(max_iteration=60))
    T = np.linalg.inv(np.asarray(r.transformation)) @ best[1]
    if free_space is not None or table is not None:
        T = _refine_scale(model, tgt, T, free_space, table)
    d, _ = cKDTree(model @ T[:3, :3].T + T[:3, 3]).query(tgt)
    return T, {"mean_distance_mm": 1000 * float(np.mean(d)), "coarse_mean_distance_mm": 1000 * best[0],
               "scale": float(np.cbrt(np.linalg.det(T[:3, :3]))), "fitness": float(r.fitness)}


def _refine_scale(model, tgt, T, free_space, table):
    """One-sided ICP cannot see an oversized model sinking into the table or bulging into space the
    cameras saw empty. Scan the scale around the estimate; at each, rest the model on the table
    (``table``: (normal, offset)), refit the rigid pose, and score the mean capture-to-model distance
    plus 1 cm per unit share of model points in seen free space."""
    import open3d as o3d
    from scipy.spatial import cKDTree

    reg = o3d.pipelines.registration
    s0 = float(np.cbrt(np.linalg.det(T[:3, :3])))
    R = T[:3, :3] / s0
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tgt))
    best = None
    for s in s0 * np.linspace(0.7, 1.3, 31):
        Tk = np.eye(4)
        Tk[:3, :3] = s * R
        pts = model @ Tk[:3, :3].T
        Tk[:3, 3] = T[:3, 3] + (model.mean(0) @ (T[:3, :3] - Tk[:3, :3]).T)
        for _ in range(2):
            if table is not None:  # rest on the table
                n, off = table
                h = (pts + Tk[:3, 3]) @ n + off
                Tk[:3, 3] -= n * np.min(h)
            dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts + Tk[:3, 3]))
            r = reg.registration_icp(src, dst, 0.006, np.eye(4), reg.TransformationEstimationPointToPoint(),
                                     reg.ICPConvergenceCriteria(max_iteration=40))
            Tk = np.linalg.inv(np.asarray(r.transformation)) @ Tk
            pts = model @ Tk[:3, :3].T
        if table is not None:
            n, off = table
            Tk[:3, 3] -= n * np.min((pts + Tk[:3, 3]) @ n + off)
        placed = pts + Tk[:3, 3]
        d, _ = cKDTree(placed).query(tgt)
        score = float(np.mean(d)) + (0.01 * float(np.mean(free_space(placed))) if free_space is not None else 0.0)
        if best is None or score < best[0]:
            best = (score, Tk)
    return best[1]


def import_mesh(mesh_path, capture_dir, out_dir, name: str | None = None, segment_id: int | None = None,
                density: float = 400.0, fusion: FusionConfig | None = None, resting: bool = True) -> dict:
    """Write ``mesh_path`` as a package at ``out_dir``, placed on object ``segment_id`` (the largest
    by default) of the capture; ``resting``: the object stands on the table. Returns a report."""
    import trimesh


    t0 = time.time()
    fusion = fusion or FusionConfig()
    mesh = load_mesh(mesh_path)
    cap = load_capture(capture_dir)
    seg, plane = pick_segment(cap, fusion, segment_id)
    up = plane.normal if plane is not None else np.array([0.0, 0.0, 1.0])

    inside = replace(fusion, carve_margin_voxels=2.0)  # a little inside the surface

    def free_space(pts):  # model points the cameras saw through
        return seen_free(cap, pts, inside) >= fusion.carve_min_views

    T, fit = align_to_points(mesh, seg.points, up=up, free_space=free_space,
                             table=None if plane is None or not resting else (plane.normal, plane.offset))
    placed = mesh.copy()
    placed.apply_transform(T)
    # the package frame: the table frame, origin at the footprint centre
    F = plane.frame() if plane is not None else np.eye(4)
    local = placed.copy()
    local.apply_transform(np.linalg.inv(F))
    b = local.bounds
    shift = np.eye(4)
    shift[:3, 3] = [-(b[0, 0] + b[1, 0]) / 2, -(b[0, 1] + b[1, 1]) / 2, -b[0, 2]]
    local.apply_transform(shift)
    hulls, _ = decompose(local, CoacdConfig(preprocess_mode="auto"))
    volume = float(local.volume) if local.is_watertight else float(sum(h.volume for h in hulls))
    mass = volume * density
    com, inertia = inertia_of(local if local.is_watertight else trimesh.util.concatenate(hulls), mass)
    name = name or Path(mesh_path).stem
    capture_pose = F @ np.linalg.inv(shift)
    metrics = {"alignment": fit, "hulls": len(hulls), "watertight_input": bool(mesh.is_watertight),
               "volume_m3": volume}
    spec = AssetSpec(name, name, [LinkSpec(name, [local], hulls, mass, com, inertia)],
                     keypoints={"top": {"link": name, "position": [0.0, 0.0, float(local.bounds[1, 2])]}},
                     density=density,
                     provenance={"kind": "reconstructed", "method": "external mesh aligned to capture depth",
                                 "source_mesh": str(mesh_path), "capture": str(capture_dir), "segment_id": seg.id,
                                 "metrics": metrics},
                     extra={"capture_pose": capture_pose.tolist(), "import_transform": T.tolist()})
    path = write_package(spec, out_dir, overwrite=True)
    return {"package": str(path), "capture_pose": capture_pose.tolist(), "metrics": metrics,
            "seconds": round(time.time() - t0, 2)}

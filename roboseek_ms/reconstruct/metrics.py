"""Reconstruction metrics, and the conventions behind them.

- Chamfer-L1 (mm): accuracy = mean distance from points sampled on the reconstruction to the
  ground truth; completeness = mean distance from ground-truth points to the reconstruction;
  chamfer = (accuracy + completeness) / 2. Two ground truths: the *full* surface (samples of the
  union of the object's exact convex parts, interior faces between parts removed) and the *visible*
  surface (the noise-free depth of the capture, back-projected: what the cameras could see). For
  the visible figures the reconstruction's own samples on its contact face with the table (within
  ``contact_band`` of z = 0 in the object frame, facing down) are left out: no camera sees them.
- F-score at tau: 2PR / (P + R), P = share of reconstruction samples within tau of the ground
  truth, R = share of ground-truth points within tau of the reconstruction.
- Volume IoU: occupancy of both solids on a regular grid (``pitch``, coarsened where the grid
  would exceed ``max_points``; the pitch used is reported) over their joint bounds.

Memory stays bounded by the chunk sizes below, whatever the point counts: no step builds a
matrix of points by points (nearest neighbours go through KD-trees).
- Hulls: count, and the summed hull volume over the solid's volume (1 = a tight decomposition).
- Joints: the angle between axes (degrees, sign-free for the line), and the origin error: the
  distance from the true joint origin (on the hinge, at the object) to the estimated axis line for
  revolute joints (mm), zero for prismatic ones (their origin is any point).
"""

from __future__ import annotations

import math

import numpy as np


CHUNK = 1 << 18
"""Points per block in the point-in-solid tests: memory ~ CHUNK x faces of one part."""


def _convex_inside(parts, pts: np.ndarray, eps: float = 1e-6, chunk: int = CHUNK) -> np.ndarray:
    """Points strictly inside any of the convex ``parts``; only points in a part's bounding box
    are tested against its planes, ``chunk`` at a time."""
    inside = np.zeros(len(pts), dtype=bool)
    for p in parts:
        lo, hi = p.bounds
        n = p.face_normals
        d = (p.triangles[:, 0] * n).sum(-1)
        for s in range(0, len(pts), chunk):
            block = pts[s:s + chunk]
            cand = np.flatnonzero(np.all((block > lo - eps) & (block < hi + eps), axis=1))
            if len(cand):
                inside[s + cand] |= np.all(block[cand] @ n.T - d < -eps, axis=1)
    return inside


def sample_parts_surface(parts, n: int = 60000, seed: int = 0) -> np.ndarray:
    """Points on the outer surface of a union of convex parts (faces inside other parts dropped)."""
    import trimesh

    areas = np.array([p.area for p in parts])
    counts = np.maximum((n * areas / areas.sum()).astype(int), 1)
    out = []
    for i, (p, k) in enumerate(zip(parts, counts)):
        pts, _ = trimesh.sample.sample_surface(p, k, seed=seed + i)
        others = [q for j, q in enumerate(parts) if j != i]
        if others:
            pts = pts[~_convex_inside(others, pts, eps=1e-5)]
        out.append(pts)
    return np.concatenate(out)


def sample_mesh(mesh, n: int = 60000, seed: int = 0):
    """Surface samples and their face normals."""
    import trimesh

    pts, fi = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return pts, mesh.face_normals[fi]


def surface_metrics(pred: np.ndarray, gt: np.ndarray, taus=(0.005, 0.010)) -> dict:
    from scipy.spatial import cKDTree

    if len(pred) == 0 or len(gt) == 0:
        raise ValueError(f"surface_metrics: empty point set (prediction {len(pred)}, ground truth {len(gt)})")
    d_pg, _ = cKDTree(gt).query(pred)
    d_gp, _ = cKDTree(pred).query(gt)
    out = {"accuracy_mm": 1000 * float(d_pg.mean()), "completeness_mm": 1000 * float(d_gp.mean())}
    out["chamfer_l1_mm"] = (out["accuracy_mm"] + out["completeness_mm"]) / 2
    for t in taus:
        p, r = float((d_pg < t).mean()), float((d_gp < t).mean())
        out[f"fscore_{round(t * 1000)}mm"] = 0.0 if p + r == 0 else 2 * p * r / (p + r)
    return out


def _occupancy_scene(mesh):
    import open3d as o3d
    import open3d.core as o3c

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3c.Tensor(np.asarray(mesh.vertices, np.float32)), o3c.Tensor(np.asarray(mesh.faces, np.uint32)))
    return scene


def mesh_occupancy(mesh, pts: np.ndarray, scene=None) -> np.ndarray:
    import open3d.core as o3c

    scene = scene or _occupancy_scene(mesh)
    return scene.compute_occupancy(o3c.Tensor(pts.astype(np.float32))).numpy() > 0.5


def volume_overlap(mesh, gt_parts, pitch: float = 0.002, max_points: int = 16_000_000, chunk: int = CHUNK * 4) -> dict:
    """Volume IoU, and the reconstruction's volume over the ground truth's (both from the grid, so
    that overlapping ground-truth parts count once). The grid is built and tested a slab of about
    ``chunk`` points at a time; beyond ``max_points`` points the pitch grows to fit."""
    lo = np.minimum(mesh.bounds[0], np.min([p.bounds[0] for p in gt_parts], 0))
    hi = np.maximum(mesh.bounds[1], np.max([p.bounds[1] for p in gt_parts], 0))
    cells = float(np.prod(np.maximum(hi - lo, pitch) / pitch))
    if cells > max_points:
        pitch *= (cells / max_points) ** (1 / 3)
    axes = [np.arange(a + pitch / 2, b, pitch) for a, b in zip(lo, hi)]
    scene = _occupancy_scene(mesh)
    per_x = max(len(axes[1]) * len(axes[2]), 1)
    step = max(1, chunk // per_x)
    both = either = n_a = n_b = 0
    for s in range(0, len(axes[0]), step):
        pts = np.stack(np.meshgrid(axes[0][s:s + step], axes[1], axes[2], indexing="ij"), -1).reshape(-1, 3)
        a = mesh_occupancy(mesh, pts, scene)
        b = _convex_inside(gt_parts, pts)
        both, either = both + int((a & b).sum()), either + int((a | b).sum())
        n_a, n_b = n_a + int(a.sum()), n_b + int(b.sum())
    return {"volume_iou": both / either if either else 0.0,
            "volume_ratio": n_a / n_b if n_b else float("nan"), "volume_pitch_m": float(pitch)}


def hull_metrics(hulls, mesh) -> dict:
    vol = sum(h.volume for h in hulls)
    return {"hulls": len(hulls), "hull_volume_ratio": float(vol / mesh.volume) if mesh.volume > 0 else math.nan}


def joint_errors(est: dict, gt: dict) -> dict:
    """``est``/``gt``: {type, axis, origin (a point on the axis)} in the same frame."""
    a = np.asarray(est["axis"], float)
    b = np.asarray(gt["axis"], float)
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    out = {"type_correct": est["type"] == gt["type"],
           "axis_error_deg": math.degrees(math.acos(min(1.0, abs(float(a @ b)))))}
    if gt["type"] == "revolute":
        p, q = np.asarray(est["origin"], float), np.asarray(gt["origin"], float)
        w = q - p  # the true hinge point's distance from the estimated axis line
        out["origin_error_mm"] = 1000 * float(np.linalg.norm(w - (w @ a) * a))
    else:
        out["origin_error_mm"] = 0.0
    return out

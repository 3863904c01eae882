"""``roboseek reconstruct``: capture folder -> one asset package per object, and a report.

Per object: segmentation, TSDF surface, carved watertight solid (``fusion``), CoACD convex
decomposition (parameters recorded, results cached by content hash), mass from the solid's volume
and a density, one package with ``capture_pose`` (package frame -> capture world) and the metrics
that can be computed: always the geometry's own (volume, hulls, watertightness), and against the
ground truth when the capture carries one (``roboseek capture`` writes it).
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from roboseek_ms.reconstruct import metrics as M
from roboseek_ms.reconstruct.capture import CaptureError, load_capture
from roboseek_ms.reconstruct.fusion import (
    FusionConfig,
    ObjectReconstruction,
    is_closed,
    reconstruct_object,
    segment,
    simplify,
)
from roboseek_ms.reconstruct.package import AssetSpec, LinkSpec, link_poses, read_package, write_package
from roboseek_ms.utils.io import save_atomic

SET_REPORT = "reconstruction.json"
"""The report of the package set a reconstruction writes, beside its packages."""


@dataclass(frozen=True)
class CoacdConfig:
    """CoACD's parameters (Wei et al., SIGGRAPH 2022); the mesh is watertight already, so its
    manifold pre-processing is off."""

    threshold: float = 0.08
    max_convex_hull: int = 32
    resolution: int = 500
    mcts_nodes: int = 10
    mcts_iterations: int = 60
    mcts_max_depth: int = 2
    preprocess_mode: str = "off"
    seed: int = 0
    input_faces: int = 4000
    """The mesh is decimated to this many faces first (CoACD's time grows with them)."""


@dataclass(frozen=True)
class ReconstructConfig:
    fusion: FusionConfig = field(default_factory=FusionConfig)
    coacd: CoacdConfig = field(default_factory=CoacdConfig)
    density: float = 400.0
    """kg/m^3, for the mass from the watertight volume."""
    friction: tuple[float, float] = (0.8, 0.6)


def cache_dir() -> Path:
    root = os.environ.get("ROBOSEEK_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "roboseek_ms")
    return Path(root) / "coacd"


def decompose(mesh, cfg: CoacdConfig = CoacdConfig(), cache: Path | None = None) -> tuple[list, bool]:
    """Convex parts of a watertight mesh. Returns (parts, cache_hit)."""
    import coacd
    import trimesh


    mesh = simplify(mesh, cfg.input_faces)
    key = hashlib.sha256(np.ascontiguousarray(mesh.vertices, np.float64).tobytes()
                         + np.ascontiguousarray(mesh.faces, np.int64).tobytes()
                         + json.dumps(asdict(cfg), sort_keys=True).encode()).hexdigest()[:24]
    cache = cache or cache_dir()
    path = cache / f"{key}.npz"
    if path.exists():
        data = np.load(path)
        n = int(data["n"])
        return [trimesh.Trimesh(data[f"v{i}"], data[f"f{i}"], process=False) for i in range(n)], True
    coacd.set_log_level("error")
    raw = coacd.run_coacd(coacd.Mesh(np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64)),
                          threshold=cfg.threshold, max_convex_hull=cfg.max_convex_hull,
                          preprocess_mode=cfg.preprocess_mode, resolution=cfg.resolution,
                          mcts_nodes=cfg.mcts_nodes, mcts_iterations=cfg.mcts_iterations,
                          mcts_max_depth=cfg.mcts_max_depth, seed=cfg.seed)
    parts = []
    for v, _f in raw:
        h = _hull_or_none(np.asarray(v, float))
        if h is not None:
            parts.append(h)
    if not parts:
        raise ValueError("CoACD returned no convex part with volume (degenerate mesh?)")
    save_atomic(lambda tmp: np.savez(tmp, n=len(parts), **{f"v{i}": p.vertices for i, p in enumerate(parts)},
                                     **{f"f{i}": p.faces for i, p in enumerate(parts)}), path)
    return parts, False


def _hull_or_none(points: np.ndarray, min_volume: float = 1e-9):
    """Convex hull of a CoACD part, or None where the part is flat or degenerate.

    CoACD now and then returns a sliver: three points, or points on one plane. qhull cannot build a
    3-D hull of those and raises; such a part has no volume, so it is left out.
    """
    import trimesh
    from scipy.spatial import QhullError

    pts = np.unique(np.round(points, 9), axis=0)
    if len(pts) < 4:
        return None
    centred = pts - pts.mean(axis=0)
    if np.linalg.matrix_rank(centred, tol=1e-7) < 3:
        return None
    try:
        h = trimesh.convex.convex_hull(pts)
    except QhullError:
        return None
    if len(h.faces) < 4 or not h.is_volume or h.volume <= min_volume:
        return None
    return h


def inertia_of(mesh, mass: float):
    m = mesh.copy()
    m.density = mass / m.volume
    return tuple(m.center_mass), tuple(np.maximum(np.diag(m.moment_inertia), 1e-8))


def ground_truth_metrics(rec: ObjectReconstruction, mesh_o, gt_obj: dict, visible: np.ndarray | None,
                         contact_band: float = 0.002) -> dict:
    """Metrics of one reconstruction against a synthetic capture's ground truth (conventions in
    ``metrics``), in the capture's world frame."""
    import trimesh


    pkg = read_package(gt_obj["package"])
    poses = link_poses(pkg, np.asarray(gt_obj["pose"]), gt_obj.get("qpos"))
    parts = []
    for link in pkg["links"]:
        for rel in link["collision_parts"]:
            parts.append(trimesh.load(os.path.join(pkg["root"], rel), force="mesh").apply_transform(poses[link["name"]]))
    mesh_w = mesh_o.copy().apply_transform(rec.object_to_world)
    pred, normals = M.sample_mesh(mesh_w)
    full = M.sample_parts_surface(parts)
    out = {f"full_{k}": v for k, v in M.surface_metrics(pred, full).items()}
    if visible is not None and len(visible):
        h = pred @ rec.plane.normal + rec.plane.offset if rec.plane is not None else pred[:, 2] - pred[:, 2].min()
        down = normals @ (rec.plane.normal if rec.plane is not None else np.array([0, 0, 1.0])) < -0.9
        keep = ~((h < contact_band) & down)
        out.update({f"visible_{k}": v for k, v in M.surface_metrics(pred[keep], visible).items()})
    out.update(M.volume_overlap(mesh_w, parts))
    out["ground_truth"] = gt_obj["name"]
    return out


def _match_ground_truth(rec: ObjectReconstruction, gt: dict) -> dict | None:
    """The ground-truth object whose visible points lie nearest the segment's centroid."""
    best, best_d = None, np.inf
    c = rec.points.mean(0)
    for obj in gt["objects"]:
        pts = gt["visible"].get(f"object_{obj['id']}")
        if pts is None or not len(pts):
            continue
        d = float(np.linalg.norm(pts.mean(0) - c))
        if d < best_d:
            best, best_d = obj, d
    return best if best_d < 0.1 else None


def reconstruct_capture(capture_dir: str | os.PathLike, out_dir: str | os.PathLike,
                        cfg: ReconstructConfig = ReconstructConfig(), names: list[str] | None = None,
                        progress: bool = True, overwrite: bool = False,
                        on_object: Callable[[dict], None] | None = None) -> dict:
    """Reconstruct every object of a capture into ``out_dir/<name>``; returns the report.

    An existing package is replaced only with ``overwrite`` (refused before any fusion). The set's
    report, ``out_dir/reconstruction.json``, is rewritten after each package with ``complete:
    false`` and gets ``complete: true`` only once every object is written, so a run killed between
    objects leaves a set marked incomplete; ``on_object(report)`` is called at the same points."""
    from tqdm import tqdm


    t0 = time.time()
    cap = load_capture(capture_dir)
    segs, plane = segment(cap, cfg.fusion)
    if names is not None and len(names) != len(segs):
        raise ValueError(f"--names gives {len(names)} names ({names}) but {capture_dir} holds {len(segs)} objects")
    out = Path(out_dir)
    targets = [names[k] if names else f"object_{seg.id}" for k, seg in enumerate(segs)]
    there = [str(out / n) for n in targets if (out / n).exists()]
    if there and not overwrite:
        raise FileExistsError(f"asset package(s) {there} exist (pass --overwrite to replace them)")
    gt = cap.ground_truth()
    report = {"capture": str(capture_dir), "complete": False, "packages_expected": targets, "objects": [],
              "config": asdict(cfg),
              "table_plane": None if plane is None else [*plane.normal.tolist(), plane.offset],
              "conventions": "metrics in mm / ratios; see roboseek_ms/reconstruct/metrics.py"}

    def written():
        save_atomic(report, out / SET_REPORT)
        if on_object is not None:
            on_object(report)

    bar = tqdm(segs, desc="reconstruct", unit="object", disable=not progress)
    for k, seg in enumerate(bar):
        t = time.time()
        name = names[k] if names else f"object_{seg.id}"
        bar.set_postfix_str(f"{name}: fuse")
        rec = reconstruct_object(cap, seg, plane, cfg.fusion, progress=progress)
        t_fuse = time.time() - t
        if not is_closed(rec.mesh) or rec.mesh.volume <= 0:
            raise ValueError(f"{capture_dir}: object {seg.id} ({name}) gives a mesh that is not closed "
                             f"(volume {rec.mesh.volume:.3g} m^3); nothing written")
        ext = rec.mesh.extents
        if ext.max() > cfg.fusion.max_object_size:  # the segment fitted; its fused solid must too
            raise ValueError(f"{capture_dir}: object {seg.id} ({name}) fuses to a solid of {np.round(ext, 3).tolist()} m, "
                             f"beyond FusionConfig.max_object_size = {cfg.fusion.max_object_size} m; nothing written")
        bar.set_postfix_str(f"{name}: decompose")
        hulls, hit = decompose(rec.mesh, cfg.coacd)
        mass = float(rec.mesh.volume * cfg.density)
        com, inertia = inertia_of(rec.mesh, mass)
        metrics = {"volume_m3": float(rec.mesh.volume), "faces": int(len(rec.mesh.faces)),
                   "closed": bool(is_closed(rec.mesh)), "watertight": bool(rec.mesh.is_watertight), **M.hull_metrics(hulls, rec.mesh),
                   "segment_points": int(len(seg.points))}
        gt_obj = _match_ground_truth(rec, gt) if gt else None
        if gt_obj is not None:
            metrics.update(ground_truth_metrics(rec, rec.mesh, gt_obj, gt["visible"].get(f"object_{gt_obj['id']}")))
        top = rec.mesh.bounds[1, 2]
        spec = AssetSpec(
            name=name, category=names[k] if names else "unknown",
            links=[LinkSpec(name, [rec.mesh], hulls, mass, com, inertia)],
            keypoints={"top": {"link": name, "position": [0.0, 0.0, float(top)]},
                       "center": {"link": name, "position": [float(x) for x in com]}},
            friction=cfg.friction, density=cfg.density,
            provenance={"kind": "reconstructed", "capture": str(capture_dir), "segment_id": seg.id,
                        "coacd": asdict(cfg.coacd), "fusion": asdict(cfg.fusion), "metrics": metrics},
            extra={"capture_pose": rec.object_to_world.tolist()})
        path = write_package(spec, out / name, overwrite=overwrite)
        metrics["seconds"] = round(time.time() - t, 2)
        metrics["seconds_fusion"] = round(t_fuse, 2)
        metrics["coacd_cache_hit"] = hit
        report["objects"].append({"name": name, "package": str(path), "segment_id": seg.id, "metrics": metrics})
        if k + 1 < len(segs):
            written()
    report["seconds"] = round(time.time() - t0, 2)
    report["complete"] = True
    written()
    return report


__all__ = ["CaptureError", "CoacdConfig", "ReconstructConfig", "decompose", "reconstruct_capture"]

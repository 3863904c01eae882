"""Articulation from captures: two joint states registered, or a category template from one.

Two captures (the first at the joint's closed end, the second opened; same object, same place):

1. Fuse each state's object surface (TSDF) and keep the surface points of each that the other state
   does not explain (farther than ``change_tol`` from the other surface): the moving part, seen
   closed (A) and opened (B).
2. Register A's moving points onto B's by ICP (point-to-plane, B's normals) from a set of starting
   rotations (none, and turns of 15..120 degrees about the six axis directions), keeping the best
   fit. A rotation under ``prismatic_max_deg`` means a prismatic joint: the axis is the
   translation's direction, the travel its length. Otherwise a revolute joint: the axis is the
   rotation's, its origin the point on the axis nearest the moving part (solving (I - R) p = t).
3. With a door template (``door_bottom`` / ``door_left`` / ``door_right``), a hinge line that
   crosses the closed panel's middle is a panel turned over (a door opened far shows its other
   face only): the hinge goes onto the panel's edge (:func:`door_hinge`).
4. Geometry: both states are carved on one grid. The moving link is what the opened state occupies
   and the closed one does not (M_B), moved back to the closed pose (M_A); the fixed link is what
   both states occupy, less the moving part in either pose.

One capture: a category template, ``drawer`` (box carcass with a sliding tray: prismatic along the
front normal, travel 0.8 of the depth) or ``door_bottom`` / ``door_left`` / ``door_right`` (a
hinged panel: revolute about the front face's bottom, left or right edge, 0..90 degrees). The moving
link is the front slab with what stands out of it (the handle). Joint damping and friction cannot be
seen in static captures; they come from the template (``TEMPLATES``).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from roboseek_ms.reconstruct.build import CoacdConfig, decompose, inertia_of
from roboseek_ms.reconstruct.capture import CaptureError, load_capture
from roboseek_ms.reconstruct.fusion import (
    FusionConfig,
    carve_grid,
    colorize,
    floor_fix,
    pick_segment,
    seen_free,
    solid_mesh,
    surface_in,
    tsdf_fuse,
    tsdf_mesh,
)
from roboseek_ms.reconstruct.package import AssetSpec, LinkSpec, link_poses, origin_matrix, read_package, write_package

TEMPLATES = {
    # physical priors per category: damping (N s/m or N m s/rad), PhysX joint friction coefficient
    # (a share of the force the joint transmits), ranges
    "drawer": {"type": "prismatic", "damping": 20.0, "friction": 0.05, "travel_of_depth": 0.8},
    "door_bottom": {"type": "revolute", "damping": 0.3, "friction": 0.05, "range": math.pi / 2},
    "door_left": {"type": "revolute", "damping": 0.3, "friction": 0.05, "range": math.pi / 2},
    "door_right": {"type": "revolute", "damping": 0.3, "friction": 0.05, "range": math.pi / 2},
}


@dataclass(frozen=True)
class ArticulationConfig:
    fusion: FusionConfig = field(default_factory=FusionConfig)
    change_tol: float = 0.006
    prismatic_max_deg: float = 4.0
    parsimony: float = 0.05
    """The unturned ICP start wins when its fitness is within this of the best."""
    max_points: int = 4000
    max_turn_deg: float = 135.0
    """Fits turning the part further than this are not joints (a slab flipped onto its back)."""
    slab: float = 0.025
    """Template fits: thickness of the front slab that moves."""
    template: str | None = None
    """Category template for damping/friction/range (and for single-capture fits)."""


@dataclass
class JointEstimate:
    type: str
    axis: np.ndarray  # unit, world frame
    origin: np.ndarray  # a point on the axis (revolute), the moving part's front (prismatic); world
    value: float  # joint value of the second state relative to the first (m or rad)
    fitness: float = 0.0
    rmse: float = 0.0
    transform: np.ndarray = field(default_factory=lambda: np.eye(4))

    def as_dict(self) -> dict:
        return {"type": self.type, "axis": self.axis.tolist(), "origin": self.origin.tolist(), "value": float(self.value),
                "fitness": float(self.fitness), "rmse_m": float(self.rmse)}


def _o3d_cloud(pts, normals=None):
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(pts, float)))
    if normals is not None:
        pc.normals = o3d.utility.Vector3dVector(np.asarray(normals, float))
    return pc


def _rot(axis, ang) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.asarray(axis, float) / np.linalg.norm(axis) * ang).as_matrix()


def changed_points(surf_a, surf_b, tol: float):
    """Surface vertices (and normals) of each state farther than ``tol`` from the other's surface."""
    from scipy.spatial import cKDTree

    # only "nearer than tol or not" matters: bounded queries are several times faster
    da, _ = cKDTree(surf_b.vertices).query(surf_a.vertices, distance_upper_bound=2 * tol)
    db, _ = cKDTree(surf_a.vertices).query(surf_b.vertices, distance_upper_bound=2 * tol)
    ma, mb = da > tol, db > tol
    return (surf_a.vertices[ma], surf_a.vertex_normals_o3d[ma]), (surf_b.vertices[mb], surf_b.vertex_normals_o3d[mb])


def _largest_clusters(pts, eps: float, keep_fraction: float = 0.1):
    if len(pts) < 10:
        return np.ones(len(pts), dtype=bool)
    labels = np.asarray(_o3d_cloud(pts).cluster_dbscan(eps, 6))
    if labels.max() < 0:
        return np.ones(len(pts), dtype=bool)
    sizes = np.bincount(labels[labels >= 0])
    good = np.nonzero(sizes >= keep_fraction * sizes.max())[0]
    return np.isin(labels, good)


def even_subsample(pts: np.ndarray, n: int, cell: float = 0.002) -> np.ndarray:
    """Indices (sorted) of at most ``n`` of ``pts`` spread evenly over the surface: one per cell of a
    grid whose cell grows by 15 % until at most ``n`` cells hold points. A random draw of the same
    size left the drawer's axis 0.2 to 2.1 degrees off by the draw on one capture."""
    if len(pts) <= n:
        return np.arange(len(pts))
    while True:
        _, idx = np.unique(np.floor(pts / cell).astype(np.int64), axis=0, return_index=True)
        if len(idx) <= n:
            return np.sort(idx)
        cell *= 1.15


def icp_with_normals(pa, na, pb, nb, T0, vs: float, tree=None):
    """Point-to-plane ICP that pairs points only when their normals agree (a panel's outer face
    never matches its inner face). Returns (T, fitness, rmse)."""
    from scipy.spatial import cKDTree
    from scipy.spatial.transform import Rotation

    tree = tree or cKDTree(pb)
    T = np.array(T0, dtype=float)
    for dist, iters in ((0.03, 15), (6 * vs, 15), (2 * vs, 25)):
        for _ in range(iters):
            q = pa @ T[:3, :3].T + T[:3, 3]
            nq = na @ T[:3, :3].T
            d, j = tree.query(q, distance_upper_bound=dist)
            ok = np.isfinite(d)
            ok[ok] &= (nq[ok] * nb[j[ok]]).sum(-1) > 0.5
            if ok.sum() < 20:
                break
            p, qb, n = q[ok], pb[j[ok]], nb[j[ok]]
            A = np.hstack([np.cross(p, n), n])
            x, *_ = np.linalg.lstsq(A, ((qb - p) * n).sum(-1), rcond=None)
            D = np.eye(4)
            D[:3, :3] = Rotation.from_rotvec(x[:3]).as_matrix()
            D[:3, 3] = x[3:]
            T = D @ T
            if np.linalg.norm(x) < 1e-7:
                break
    q = pa @ T[:3, :3].T + T[:3, 3]
    d, j = tree.query(q, distance_upper_bound=2 * vs)
    ok = np.isfinite(d)
    ok[ok] &= ((na[ok] @ T[:3, :3].T) * nb[j[ok]]).sum(-1) > 0.5
    return T, float(ok.mean()), float(np.sqrt(np.mean(d[ok] ** 2))) if ok.any() else np.inf


def _angle(T) -> float:
    return math.acos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1.0, 1.0))


def register_moving_part(pa, na, pb, nb, cfg: ArticulationConfig, free_in_b=None) -> JointEstimate:
    """Rigid transform taking the closed-state moving points ``pa`` onto the opened ones ``pb``.
    ``free_in_b(points) -> bool[N]``, when given, says which points the opened capture saw as free
    space: a candidate that moves the part into seen free space is penalised by that share."""
    from scipy.spatial import cKDTree

    ca, cb = pa.mean(0), pb.mean(0)
    # translation-only starts: the centroids matched, and the moving points' extremes matched
    # along each direction (a slid-out part shows more of itself opened than closed)
    t_starts = [cb - ca]
    for ax in np.eye(3):
        for sg in (1, -1):
            t_starts.append(ax * sg * (np.max(pb @ (sg * ax)) - np.max(pa @ (sg * ax))))
    starts = [(np.eye(3), t) for t in t_starts]
    for ax in np.eye(3):
        for sg in (1, -1):
            for deg in range(15, 121, 15):
                R0 = _rot(sg * ax, math.radians(deg))
                starts.append((R0, cb - R0 @ ca))
    best = trans = None
    vs = cfg.fusion.voxel_size
    tree = cKDTree(pb)
    for k, (R0, t0) in enumerate(starts):
        T0 = np.eye(4)
        T0[:3, :3], T0[:3, 3] = R0, t0
        T, fit, rmse = icp_with_normals(pa, na, pb, nb, T0, vs, tree)
        if _angle(T) > math.radians(cfg.max_turn_deg):
            continue  # a panel turned over onto its own back face fits as well; no hinge does that
        if free_in_b is not None:
            inner = pa - na * (2 * vs)  # just under the surface: inside the part
            fit -= float(free_in_b(inner @ T[:3, :3].T + T[:3, 3]).mean())
        score = (fit, -rmse)
        if k < len(t_starts) and (trans is None or score > trans[0]):
            trans = (score, T)
        if best is None or score > best[0]:
            best = (score, T)
    # parsimony: a planar part slid out also fits some turned poses; the start without rotation
    # wins unless a turn explains clearly more of the moving part
    (fitness, neg_rmse), T = trans if trans[0][0] >= best[0][0] - cfg.parsimony else best
    rmse = -neg_rmse
    R, t = T[:3, :3], T[:3, 3]
    from scipy.spatial.transform import Rotation

    rv = Rotation.from_matrix(R).as_rotvec()
    ang = float(np.linalg.norm(rv))
    if math.degrees(ang) < cfg.prismatic_max_deg:
        # re-fit translation only: ICP with the rotation held at identity
        T1 = np.eye(4)
        T1[:3, 3] = t
        for _ in range(3):
            moved = pa + T1[:3, 3]
            d, j = _nearest(pb, moved)
            ok = d < 2 * vs
            if ok.sum() < 10:
                break
            n = nb[j[ok]]
            # point-to-plane least squares for a pure translation
            A = n
            b = ((pb[j[ok]] - moved[ok]) * n).sum(-1)
            T1[:3, 3] += np.linalg.lstsq(A, b, rcond=None)[0]
        t = T1[:3, 3]
        axis = t / max(np.linalg.norm(t), 1e-9)
        front = pa[np.argmax(pa @ axis)]
        origin = ca + ((front - ca) @ axis) * axis
        return JointEstimate("prismatic", axis, origin, float(np.linalg.norm(t)), fitness, rmse, T1)
    axis = rv / ang
    # (I - R) p = t has a line of solutions; take the one nearest the moving part's centroid
    p, *_ = np.linalg.lstsq(np.eye(3) - R, t, rcond=None)
    p = p + ((ca - p) @ axis) * axis
    return JointEstimate("revolute", axis, p, ang, fitness, rmse, T)


DOOR_TEMPLATES = ("door_bottom", "door_left", "door_right")


def _principal_direction(d: np.ndarray) -> np.ndarray:
    """Unit direction of the largest spread of the points ``d`` about their mean."""
    _, _, vt = np.linalg.svd(d - d.mean(0), full_matrices=False)
    return vt[0]


def door_hinge(est: JointEstimate, pa, na, pb, up, template: str, axis_tol_deg: float = 20.0, inner: float = 0.2):
    """The hinge of a door (a panel turning about one of its edges) from its moving points closed
    (``pa``, normals ``na``) and opened (``pb``), given the registration's estimate ``est``.

    Why not the registration alone: a door opened far seen from above shows its inner face only,
    the closed one its outer face only. No surface is seen in both states, and the registration
    lays the outer face onto the inner one: the panel turned over, right in its opened plane,
    about an axis parallel to the hinge but through the panel's middle, turned the other way
    (measured on the library oven at 1.2 rad: 1.94 rad the wrong way, the hinge 123 mm off).

    The registration's estimate stands where its hinge line lies at the closed panel's edges or
    beyond (not within the middle ``1 - 2 * inner`` of the panel's extent across the axis) and its
    axis agrees with the template's. Otherwise the axis direction is the registration's (a flip about a parallel axis keeps it), or the
    template's (``door_bottom``: level along the front face; ``door_left`` / ``door_right``:
    vertical) where the two disagree by more than ``axis_tol_deg``. The hinge line lies in the
    closed panel's front face at one of its two edges along the axis; the opened angle turns the
    closed panel's direction from that edge onto the opened panel's (its points' principal
    direction, seen from either face). Of the two edges, the one that carries the closed panel
    nearest the opened points wins. Returns (the door's JointEstimate, a report of both edges)."""
    from scipy.spatial import cKDTree

    up = np.asarray(up, float) / np.linalg.norm(up)
    # the closed panel's outward face normal: the dominant normal of its moving points
    n0 = na.mean(0)
    f = na[na @ (n0 / max(np.linalg.norm(n0), 1e-9)) > 0.8].mean(0)
    f -= (f @ up) * up  # a door's front face stands upright
    f /= np.linalg.norm(f)
    tmpl_axis = np.cross(up, f) if template == "door_bottom" else up
    tmpl_axis /= np.linalg.norm(tmpl_axis)
    a = np.asarray(est.axis, float) if est.type == "revolute" else tmpl_axis
    a = a / np.linalg.norm(a)
    axis_source = "registration"
    if math.degrees(math.acos(min(1.0, abs(float(a @ tmpl_axis))))) > axis_tol_deg:
        a, axis_source = tmpl_axis, "template"
    f = f - (f @ a) * a
    f /= np.linalg.norm(f)
    w = np.cross(a, f)  # in the face, across the axis
    face_pts = pa[na @ f > 0.8]
    face = float(np.median((face_pts if len(face_pts) >= 20 else pa) @ f))
    sw = pa @ w
    edges = np.percentile(sw, [1, 99])
    # where the registration's hinge line crosses the closed panel (0, 1: its edges)
    across = float((np.asarray(est.origin, float) @ w - edges[0]) / max(edges[1] - edges[0], 1e-9))
    report = {"template": template, "registration": est.as_dict(), "registration_hinge_across": across}
    if est.type == "revolute" and axis_source == "registration" and not (inner < across < 1 - inner):
        return est, {**report, "hinge_from": "registration"}
    mid_a = float(pa.mean(0) @ a)
    tree = cKDTree(pb)
    cands = []
    for e, inward in ((edges[0], w), (edges[1], -w)):
        o = face * f + e * w + mid_a * a
        d = pb - o
        d -= np.outer(d @ a, a)
        u_b = _principal_direction(d)
        if u_b @ d.mean(0) < 0:
            u_b = -u_b
        theta = math.atan2(float(np.cross(inward, u_b) @ a), float(inward @ u_b))
        R = _rot(a, theta)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, o - R @ o
        dist, _ = tree.query(pa @ R.T + T[:3, 3])
        cands.append({"edge_m": float(e), "origin": o, "theta": theta, "T": T,
                      "median_gap_m": float(np.median(dist)), "fitness": float((dist < 0.01).mean())})
    best = min(cands, key=lambda c: c["median_gap_m"])
    axis, theta = (a, best["theta"]) if best["theta"] >= 0 else (-a, -best["theta"])
    out = JointEstimate("revolute", axis, best["origin"], theta, best["fitness"], best["median_gap_m"], best["T"])
    report = {**report, "hinge_from": "panel edge", "axis_from": axis_source,
              "edges": [{k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in c.items() if k != "T"}
                        for c in cands]}
    return out, report


def _nearest(ref, q):
    from scipy.spatial import cKDTree

    return cKDTree(ref).query(q)


def estimate_joint(capture_closed, capture_open, cfg: ArticulationConfig = ArticulationConfig(),
                   segment_id: int | None = None):
    """Joint of the object seen in two captures. Returns (JointEstimate, details)."""
    cap_a, cap_b = load_capture(capture_closed), load_capture(capture_open)
    seg_a, plane = pick_segment(cap_a, cfg.fusion, segment_id)
    seg_b, _ = pick_segment(cap_b, cfg.fusion, segment_id)
    surf_a = tsdf_mesh(tsdf_fuse(cap_a, cfg.fusion, seg_a.masks))
    surf_b = tsdf_mesh(tsdf_fuse(cap_b, cfg.fusion, seg_b.masks))
    if surf_a is None or surf_b is None:
        raise CaptureError(f"{capture_closed} / {capture_open}: an object fuses to an empty surface")
    (pa, na), (pb, nb) = changed_points(surf_a, surf_b, cfg.change_tol)
    # what the opening reveals inside the closed object is not the moving part: keep the opened
    # state's new points that the closed capture saw as free space
    out_a = seen_free(cap_a, pb, cfg.fusion) >= cfg.fusion.carve_min_views
    pb, nb = pb[out_a], nb[out_a]
    eps = 3 * cfg.fusion.voxel_size
    ka, kb = _largest_clusters(pa, eps), _largest_clusters(pb, eps)
    pa, na, pb, nb = pa[ka], na[ka], pb[kb], nb[kb]
    sel = even_subsample(pa, cfg.max_points)
    pa, na = pa[sel], na[sel]
    sel = even_subsample(pb, 2 * cfg.max_points)
    pb, nb = pb[sel], nb[sel]
    if len(pa) < 50 or len(pb) < 50:
        raise CaptureError(f"{capture_closed} and {capture_open}: the object looks the same in both "
                           f"({len(pa)} / {len(pb)} changed surface points); is the joint moved in the second?")
    est = register_moving_part(pa, na, pb, nb, cfg,
                               lambda q: seen_free(cap_b, q, cfg.fusion) >= cfg.fusion.carve_min_views)
    hinge = None
    if cfg.template in DOOR_TEMPLATES:
        up = plane.normal if plane is not None else np.array([0.0, 0.0, 1.0])
        est, hinge = door_hinge(est, pa, na, pb, up, cfg.template)
    return est, {"hinge": hinge, "cap_a": cap_a, "cap_b": cap_b, "seg_a": seg_a, "seg_b": seg_b, "plane": plane,
                 "surf_a": surf_a, "surf_b": surf_b, "moving_a": pa, "moving_b": pb}


def _link_geometry(details: dict, est: JointEstimate, cfg: ArticulationConfig):
    """Fixed and moving solids (table frame) from both states carved on one grid."""
    from scipy import ndimage

    cap_a, cap_b, plane = details["cap_a"], details["cap_b"], details["plane"]
    T = plane.frame() if plane is not None else np.eye(4)
    Tinv = np.linalg.inv(T)
    vs = cfg.fusion.voxel_size
    pts = np.concatenate([details["seg_a"].points, details["seg_b"].points])
    p_t = pts @ Tinv[:3, :3].T + Tinv[:3, 3]
    pad = cfg.fusion.pad_voxels * vs
    lo = np.floor(p_t.min(0) / vs) * vs - pad
    hi = np.ceil(p_t.max(0) / vs) * vs + pad
    if plane is not None:
        lo[2] = 0.0
    occ_a = carve_grid(cap_a, T, lo, hi, cfg.fusion, "state A")
    occ_b = carve_grid(cap_b, T, lo, hi, cfg.fusion, "state B")
    if plane is not None:
        occ_a, occ_b = floor_fix(occ_a, cfg.fusion), floor_fix(occ_b, cfg.fusion)
    dims = np.array(occ_a.shape)
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in dims], indexing="ij"), -1).reshape(-1, 3)
    c_w = (lo + (idx + 0.5) * vs) @ T[:3, :3].T + T[:3, 3]
    m_b = occ_b & ~ndimage.binary_dilation(occ_a, iterations=1)
    m_b = ndimage.binary_opening(m_b, iterations=1)
    # M_A: the voxels whose opened-state image lies in M_B
    Tm = est.transform
    moved = c_w @ Tm[:3, :3].T + Tm[:3, 3]
    mi = np.floor(((moved - T[:3, 3]) @ T[:3, :3] - lo) / vs).astype(int)
    inside = np.all((mi >= 0) & (mi < dims), axis=1)
    m_a = np.zeros(len(c_w), dtype=bool)
    m_a[inside] = m_b[mi[inside, 0], mi[inside, 1], mi[inside, 2]]
    m_a = ndimage.binary_closing(m_a.reshape(dims), iterations=1) & occ_a
    fixed = occ_a & occ_b & ~ndimage.binary_dilation(m_a, iterations=1) & ~m_b
    # what the closed part hid and the opened state shows free: the cavity behind a door
    revealed = ndimage.binary_opening(occ_a & ~occ_b & ~ndimage.binary_dilation(m_a, iterations=1), iterations=1)
    details["revealed"] = lo + (np.argwhere(revealed) + 0.5) * vs  # table frame
    return fixed, m_a, lo, T


def build_articulated_package(capture_closed, capture_open, out_dir, name: str = "articulated",
                              cfg: ArticulationConfig = ArticulationConfig(), density: float = 400.0,
                              segment_id: int | None = None, progress: bool = True) -> dict:
    """Estimate the joint from two captures and write a two-link asset package. Returns a report."""

    t0 = time.time()
    est, det = estimate_joint(capture_closed, capture_open, cfg, segment_id)
    fixed, mov, lo, T = _link_geometry(det, est, cfg)
    Tinv = np.linalg.inv(T)
    floor = 0.0 if det["plane"] is not None else None
    surf_a_t = surface_in(det["surf_a"], Tinv)
    m_fixed = solid_mesh(fixed, lo, cfg.fusion, surf_a_t, floor)
    m_mov = solid_mesh(mov, lo, cfg.fusion, surf_a_t, floor)
    if m_fixed is None or m_mov is None:
        raise CaptureError(f"{capture_closed} / {capture_open}: the {'fixed' if m_fixed is None else 'moving'} "
                           f"part carves away to nothing")
    method = "two-state registration" + (f", hinge from the {det['hinge']['hinge_from']}" if det["hinge"] else "")
    return _write_two_link(out_dir, name, m_fixed, m_mov, surf_a_t, est, T, cfg, density, t0,
                           {"kind": "reconstructed", "captures": [str(capture_closed), str(capture_open)],
                            "method": method, **({"hinge": det["hinge"]} if det["hinge"] else {})},
                           decompose, CoacdConfig, inertia_of, AssetSpec, LinkSpec, write_package,
                           revealed=det.get("revealed"))


INSIDE_ABOVE_FLOOR = 0.03
"""m: a door's ``inside`` keypoint this far over the floor of the cavity it hid (the library's)."""


def _write_two_link(out_dir, name, m_fixed, m_mov, surf_t, est: JointEstimate, T, cfg, density, t0, provenance,
                    decompose, CoacdConfig, inertia_of, AssetSpec, LinkSpec, write_package, revealed=None) -> dict:
    # package frame: table axes, origin under the fixed part's footprint centre
    b = m_fixed.bounds
    origin = np.array([(b[0, 0] + b[1, 0]) / 2, (b[0, 1] + b[1, 1]) / 2, b[0, 2]])
    shift = np.eye(4)
    shift[:3, 3] = -origin
    Tinv = np.linalg.inv(T)
    axis_p = Tinv[:3, :3] @ est.axis
    o_p = Tinv[:3, :3] @ est.origin + Tinv[:3, 3] - origin
    fixed_p = colorize(m_fixed.copy().apply_transform(shift), surface_in(surf_t, shift))
    # the child's frame is the joint origin frame (axes of the package), at the closed state
    to_child = np.eye(4)
    to_child[:3, 3] = -o_p
    mov_c = colorize(m_mov.copy().apply_transform(shift).apply_transform(to_child),
                     surface_in(surf_t, to_child @ shift))
    tmpl = TEMPLATES.get(cfg.template or "", {})
    if est.type == "prismatic":
        tmpl = tmpl or TEMPLATES["drawer"]
        limits = [0.0, float(est.value)]
    else:
        tmpl = tmpl or TEMPLATES["door_left"]
        limits = [0.0, float(max(est.value, tmpl.get("range", 0.0)))]
    # at most 32 hulls for the whole object: 24 for the fixed link, 8 for the moving one
    hull_f, _ = decompose(fixed_p, CoacdConfig(max_convex_hull=24))
    hull_m, _ = decompose(mov_c, CoacdConfig(max_convex_hull=8))
    links = []
    for lname, mesh, hulls in (("base", fixed_p, hull_f), ("moving", mov_c, hull_m)):
        mass = float(mesh.volume * density)
        com, inertia = inertia_of(mesh, mass)
        links.append(LinkSpec(lname, [mesh], hulls, mass, com, inertia))
    joint = {"name": f"{name}_joint", "type": est.type, "parent": "base", "child": "moving",
             "axis": [float(x) for x in axis_p], "origin": {"xyz": [float(x) for x in o_p], "rpy": [0.0, 0.0, 0.0]},
             "limits": limits, "damping": tmpl["damping"], "friction": tmpl["friction"]}
    top = mov_c.bounds
    front = [float(top[0, 0]), float((top[0, 1] + top[1, 1]) / 2), float((top[0, 2] + top[1, 2]) / 2)]
    if est.type == "revolute":
        # a door's handle need not sit mid-panel (an oven's bar is near the top): what stands out
        # furthest toward the front (-x), within 1 cm of it, its middle across and its median
        # height (the carving leaves a skirt under a bar that the cameras above do not see past)
        v = mov_c.vertices[mov_c.vertices[:, 0] < top[0, 0] + 0.01]
        front = [float(top[0, 0]), float((v[:, 1].min() + v[:, 1].max()) / 2), float(np.median(v[:, 2]))]
    kp = {"moving_front": {"link": "moving", "position": front},
          "base_top": {"link": "base", "position": [0.0, 0.0, float(fixed_p.bounds[1, 2])]}}
    if est.type == "revolute" and revealed is not None and len(revealed) >= 20:
        # the cavity the door hid: across, the middle of what the opened state shows of it; in
        # depth, from its front to the back of the fixed part (the cameras see only its front);
        # up, over its floor
        r = revealed - origin  # package frame (the base link's)
        lo_r, hi_r = np.percentile(r, 5, 0), np.percentile(r, 95, 0)
        back = float(fixed_p.bounds[1, 0])
        kp["inside"] = {"link": "base", "position": [float((lo_r[0] + back) / 2), float((lo_r[1] + hi_r[1]) / 2),
                                                     float(np.percentile(r[:, 2], 2) + INSIDE_ABOVE_FLOOR)]}
    fb = fixed_p.bounds
    capture_pose = T @ np.linalg.inv(shift)
    metrics = {"joint": est.as_dict(), "hulls": len(hull_f) + len(hull_m),
               "volume_m3": {"base": float(fixed_p.volume), "moving": float(mov_c.volume)}}
    spec = AssetSpec(name, "articulated", links, keypoints=kp, joints=[joint], density=density,
                     provenance={**provenance, "articulation": asdict(cfg), "metrics": metrics},
                     extra={"capture_pose": capture_pose.tolist(),
                            # the fixed part's extents (D, W, H over the table), as the library gives them
                            "size": [float(fb[1, 0] - fb[0, 0]), float(fb[1, 1] - fb[0, 1]), float(fb[1, 2])]})
    path = write_package(spec, Path(out_dir), overwrite=True)
    return {"package": str(path), "joint": joint, "estimate_world": est.as_dict(), "capture_pose": capture_pose.tolist(),
            "metrics": metrics, "seconds": round(time.time() - t0, 2)}


def fit_template(capture, template: str, out_dir=None, name: str = "articulated",
                 cfg: ArticulationConfig = ArticulationConfig(), front=(-1.0, 0.0, 0.0), density: float = 400.0,
                 segment_id: int | None = None) -> dict:
    """Joint from one capture by a category template (see the module docstring). ``front``: the
    outward normal of the object's front face in the table frame (the robot's side, -x, by
    default). Writes a package when ``out_dir`` is given."""
    if template not in TEMPLATES:
        raise KeyError(f"unknown articulation template {template!r}; valid: {sorted(TEMPLATES)}")
    from scipy import ndimage

    cap = load_capture(capture)
    seg, plane = pick_segment(cap, cfg.fusion, segment_id)
    T = plane.frame() if plane is not None else np.eye(4)
    Tinv = np.linalg.inv(T)
    vs = cfg.fusion.voxel_size
    p_t = seg.points @ Tinv[:3, :3].T + Tinv[:3, 3]
    f = np.asarray(front, float)
    f /= np.linalg.norm(f)
    up = np.array([0.0, 0.0, 1.0])
    side = np.cross(up, f)  # the front face's "left" as seen facing it
    # the box without protrusions: robust extents along front / side / up
    s_f, s_s, s_u = p_t @ f, p_t @ side, p_t @ up
    face = np.percentile(s_f, 97)  # the front face (the handle stands out of it)
    back = np.percentile(s_f, 1)
    # the moving panel's outline: the points within a slab of the front face
    fr = np.abs(s_f - face) < cfg.slab
    lo_s, hi_s = np.percentile(s_s[fr], [1, 99])
    lo_u, hi_u = np.percentile(s_u[fr], [1, 99])
    depth = face - back
    t = TEMPLATES[template]
    mid_s, mid_u = (lo_s + hi_s) / 2, (lo_u + hi_u) / 2
    if template == "drawer":
        axis = f
        origin = face * f + mid_s * side + mid_u * up
        limits = [0.0, float(t["travel_of_depth"] * depth)]
    else:
        # ``side`` points to the right of a person facing the front: their left is its low end
        edge = {"door_bottom": (lo_u, "u"), "door_left": (lo_s, "s"), "door_right": (hi_s, "s")}[template]
        if edge[1] == "u":
            axis = side.copy()  # door falls outward: rotating about +side turns up toward +front
            origin = face * f + mid_s * side + edge[0] * up
            if np.cross(axis, up) @ f < 0:
                axis = -axis
        else:
            axis = up.copy()
            origin = face * f + edge[0] * side + mid_u * up
            # opening swings the free edge outward (toward +front)
            free = (hi_s if template == "door_left" else lo_s) - edge[0]
            if np.cross(axis, free * side) @ f < 0:
                axis = -axis
        limits = [0.0, float(t["range"])]
    est = JointEstimate(t["type"], T[:3, :3] @ axis, T[:3, :3] @ origin + T[:3, 3], limits[1])
    report = {"template": template, "estimate_world": est.as_dict(), "limits": limits,
              "box": {"depth": float(depth), "width": float(hi_s - lo_s), "height": float(hi_u - lo_u)}}
    if out_dir is None:
        return report

    lo = np.floor(p_t.min(0) / vs) * vs - cfg.fusion.pad_voxels * vs
    hi = np.ceil(p_t.max(0) / vs) * vs + cfg.fusion.pad_voxels * vs
    if plane is not None:
        lo[2] = 0.0
    occ = carve_grid(cap, T, lo, hi, cfg.fusion)
    occ = ndimage.binary_fill_holes(floor_fix(occ, cfg.fusion) if plane is not None else occ)
    dims = np.array(occ.shape)
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in dims], indexing="ij"), -1).reshape(-1, 3)
    c = lo + (idx + 0.5) * vs
    mov = (c @ f > face - cfg.slab).reshape(dims) & occ
    fixed = occ & ~ndimage.binary_dilation(mov, iterations=1)
    surf_t = surface_in(tsdf_mesh(tsdf_fuse(cap, cfg.fusion, seg.masks)), Tinv)
    floor = 0.0 if plane is not None else None
    m_fixed, m_mov = solid_mesh(fixed, lo, cfg.fusion, surf_t, floor), solid_mesh(mov, lo, cfg.fusion, surf_t, floor)
    if m_fixed is None or m_mov is None:
        raise CaptureError(f"{capture}: the template {template!r} leaves an empty part")
    tcfg = ArticulationConfig(**{**asdict(cfg), "fusion": cfg.fusion, "template": template})
    est.value = limits[1]
    out = _write_two_link(out_dir, name, m_fixed, m_mov, surf_t, est, T, tcfg, density, time.time(),
                          {"kind": "reconstructed", "captures": [str(capture)], "method": f"template {template}"},
                          decompose, CoacdConfig, inertia_of, AssetSpec, LinkSpec, write_package)
    return {**report, **out}


def ground_truth_joint(capture) -> dict | None:
    """The true joint of the first articulated object of a synthetic capture, in its world frame."""

    gt = load_capture(capture).ground_truth()
    if gt is None:
        return None
    for obj in gt["objects"]:
        pkg = read_package(obj["package"])
        if not pkg.get("joints"):
            continue
        j = pkg["joints"][0]
        poses = link_poses(pkg, np.asarray(obj["pose"]), {})
        F = poses[j["parent"]] @ origin_matrix(j["origin"])
        axis = F[:3, :3] @ (np.asarray(j["axis"], float) / np.linalg.norm(j["axis"]))
        return {"type": j["type"], "axis": axis.tolist(), "origin": F[:3, 3].tolist(),
                "value": float(obj.get("qpos", {}).get(j["name"], 0.0)), "name": obj["name"], "limits": j["limits"]}
    return None


__all__ = ["ArticulationConfig", "DOOR_TEMPLATES", "door_hinge", "JointEstimate", "TEMPLATES", "build_articulated_package", "estimate_joint",
           "fit_template", "ground_truth_joint"]

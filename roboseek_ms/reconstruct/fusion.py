"""From a capture folder to one closed, coloured mesh per object.

1. Table plane: RANSAC over the back-projected points that are not on an object.
2. Segmentation: the capture's instance masks when it has them; otherwise the points above the
   plane are clustered (DBSCAN) and every pixel takes the label of the cluster its point lies on.
3. Surface: TSDF fusion of each object's masked depth in open3d's tensor ``VoxelBlockGrid`` (the
   legacy ``ScalableTSDFVolume`` of open3d 0.20 returns empty meshes), marching cubes over it.
4. Solid: a TSDF surface is open where no camera looked (the underside on the table, the inside of a
   closed drawer). The watertight solid comes from space carving: a voxel of the object's box
   above the table is free when at least ``carve_min_views`` depth readings see past it; what is
   left is the object. Enclosed cavities are filled, stray islands dropped, the occupancy smoothed
   and meshed (marching cubes), and every vertex near the TSDF surface is moved onto it along the
   surface normal, so the closed mesh keeps the fused surface's accuracy where there was one.
5. Cleanup: largest components, simplification to a face budget, watertightness checked.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from roboseek_ms.reconstruct.capture import Capture, CaptureError


@dataclass(frozen=True)
class FusionConfig:
    voxel_size: float = 0.0025
    trunc_voxels: float = 4.0
    depth_max: float = 1.5
    carve_margin_voxels: float = 1.0
    """A voxel is seen as free when it lies this far in front of a depth reading."""
    carve_min_views: int = 2
    """...by at least this many views (one flying pixel carves nothing)."""
    pad_voxels: int = 4
    snap_voxels: float = 1.5
    """Vertices of the carved solid within this distance of the TSDF surface move onto it."""
    face_budget: int = 30000
    """Faces of the visual mesh (the convex decomposition gets its own, smaller budget)."""
    plane_threshold: float = 0.004
    cluster_eps: float = 0.012
    min_object_points: int = 200
    ransac_iters: int = 1000
    ransac_seed: int = 0
    """The table plane's RANSAC: its own seeded sampler over points in a fixed order (open3d's
    ``segment_plane`` and ``voxel_down_sample`` gave another plane on every run of the same capture)."""
    above_table: float = 0.006
    """Points this far above the table plane are object candidates (unmasked captures)."""
    max_object_size: float = 0.75
    """Largest plausible object extent (m) along any world axis (the library's largest, the oven, is
    0.44 m). A segment beyond it (a mask that marks the table, wrong intrinsics) is refused before
    fusion: it also bounds the fusion and carving grids, (size / voxel_size)^3 voxels."""

    def __post_init__(self):
        for name in ("voxel_size", "depth_max", "max_object_size"):
            if not getattr(self, name) > 0:
                raise ValueError(f"FusionConfig.{name} must be > 0, got {getattr(self, name)!r}")
        if self.min_object_points < 1:
            raise ValueError(f"FusionConfig.min_object_points must be >= 1, got {self.min_object_points}")


@dataclass
class Segment:
    id: int
    masks: list  # per frame [H, W] bool
    points: np.ndarray  # [N, 3] world, back-projected masked depth (subsampled)


@dataclass
class Plane:
    normal: np.ndarray  # unit, pointing at the cameras
    offset: float  # n . x + offset = 0

    def frame(self) -> np.ndarray:
        """Table frame -> world: z along the normal, origin nearest the world origin, x the world
        x projected onto the plane."""
        n = self.normal
        x = np.array([1.0, 0.0, 0.0]) - n[0] * n
        if np.linalg.norm(x) < 1e-6:
            x = np.array([0.0, 1.0, 0.0]) - n[1] * n
        x /= np.linalg.norm(x)
        T = np.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(n, x), n, -self.offset * n
        return T


def backproject(depth: np.ndarray, K: np.ndarray, cam_to_world: np.ndarray, sel: np.ndarray | None = None,
                stride: int = 1) -> np.ndarray:
    """World points of the pixels with a reading (and in ``sel``), every ``stride``-th pixel."""
    valid = depth > 0
    if sel is not None:
        valid &= sel
    if stride > 1:
        sub = np.zeros_like(valid)
        sub[::stride, ::stride] = True
        valid &= sub
    v, u = np.nonzero(valid)
    z = depth[v, u]
    pts = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)
    return pts @ cam_to_world[:3, :3].T + cam_to_world[:3, 3]


def _o3d_points(pts: np.ndarray):
    import open3d as o3d

    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(np.asarray(pts, dtype=np.float64))
    return pc


def canonical_order(pts: np.ndarray) -> np.ndarray:
    """Points sorted by (x, y, z): open3d's parallel hash maps return them in another order each run,
    and every seeded subsample or clustering downstream depends on the order."""
    pts = np.asarray(pts)
    return pts[np.lexsort(pts.T[::-1])] if len(pts) else pts


def ransac_plane(pts: np.ndarray, threshold: float, iters: int = 1000, seed: int = 0, batch: int = 100):
    """The plane with the most points within ``threshold`` (3-point RANSAC, seeded), refitted by least
    squares on its inliers. Returns (unit normal, d, inlier count) with n.p + d = 0, or None."""
    pts = np.asarray(pts, float)
    if len(pts) < 3:
        return None
    rng = np.random.default_rng(seed)
    best_n, best = None, -1
    for start in range(0, iters, batch):
        k = min(batch, iters - start)
        tri = pts[rng.integers(0, len(pts), (k, 3))]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        norm = np.linalg.norm(n, axis=1)
        ok = norm > 1e-12
        if not ok.any():
            continue
        n, p0 = n[ok] / norm[ok, None], tri[ok, 0]
        d = -(n * p0).sum(1)
        counts = (np.abs(pts @ n.T + d) < threshold).sum(0)
        i = int(np.argmax(counts))
        if counts[i] > best:
            best, best_n = int(counts[i]), (n[i], d[i])
    if best_n is None:
        return None
    inl = pts[np.abs(pts @ best_n[0] + best_n[1]) < threshold]
    c = inl.mean(0)
    n = np.linalg.svd(inl - c, full_matrices=False)[2][-1]
    if n @ best_n[0] < 0:
        n = -n
    d = -float(n @ c)
    return n, d, int((np.abs(pts @ n + d) < threshold).sum())


def estimate_table_plane(cap: Capture, cfg: FusionConfig, exclude: list | None = None) -> Plane | None:
    pts = []
    for i, f in enumerate(cap.frames):
        sel = None if exclude is None else ~exclude[i]
        pts.append(backproject(f.depth, cap.K, f.cam_to_world, sel, stride=4))
    pts = np.concatenate(pts)
    if len(pts) < 100:
        return None
    pts = canonical_order(np.asarray(_o3d_points(pts).voxel_down_sample(cfg.voxel_size * 2).points))
    fit = ransac_plane(pts, cfg.plane_threshold, cfg.ransac_iters, cfg.ransac_seed)
    if fit is None or fit[2] < 0.2 * len(pts):
        return None
    n, d, _ = fit
    eye = np.mean([f.cam_to_world[:3, 3] for f in cap.frames], 0)
    if n @ eye + d < 0:
        n, d = -n, -d
    return Plane(n, d)


def segment(cap: Capture, cfg: FusionConfig) -> tuple[list[Segment], Plane | None]:
    """Objects of a capture with their per-frame masks, and the table plane. Each object must have
    ``cfg.min_object_points`` depth points and fit in ``cfg.max_object_size``."""
    if cap.has_masks:
        ids = sorted(set(np.unique(np.concatenate([np.unique(f.mask) for f in cap.frames]))) - {0})
        plane = estimate_table_plane(cap, cfg, exclude=[f.mask > 0 for f in cap.frames])
        segs, counts = [], {}
        for i in ids:
            masks = [f.mask == i for f in cap.frames]
            pts = np.concatenate([backproject(f.depth, cap.K, f.cam_to_world, m, stride=2)
                                  for f, m in zip(cap.frames, masks)])
            counts[int(i)] = len(pts)
            if len(pts) >= cfg.min_object_points:
                segs.append(Segment(int(i), masks, pts))
        if not segs:
            if any(counts.values()):
                raise CaptureError(f"{cap.root / 'frames'}: no masked object has FusionConfig.min_object_points = "
                                   f"{cfg.min_object_points} depth points (points per mask id, every 2nd pixel, over "
                                   f"{len(cap.frames)} views: {counts}); capture more views or closer")
            raise CaptureError(f"{cap.root / 'frames'}: the instance masks hold no object with depth readings "
                               f"(ids seen: {[int(i) for i in ids]})")
    else:
        segs, plane = _segment_by_clustering(cap, cfg)
    for s in segs:
        check_object_size(cap, s, cfg)
    return segs, plane


def check_object_size(cap: Capture, seg: Segment, cfg: FusionConfig) -> None:
    """Refuse a segment larger than a plausible object (robust extent: 0.5th to 99.5th percentile of
    its points along each world axis, so a few flying pixels do not count)."""
    lo, hi = np.percentile(seg.points, [0.5, 99.5], axis=0)
    ext = hi - lo
    if ext.max() > cfg.max_object_size:
        raise CaptureError(f"{cap.root}: object {seg.id} spans {np.round(ext, 3).tolist()} m, beyond "
                           f"FusionConfig.max_object_size = {cfg.max_object_size} m: does its mask mark the table, or "
                           f"are cameras.json's intrinsics and cam_to_world right? Nothing fused")


def pick_segment(cap: Capture, cfg: FusionConfig, segment_id: int | None = None) -> tuple[Segment, Plane | None]:
    """One object of a capture: ``segment_id``, or the one with the most depth points."""
    segs, plane = segment(cap, cfg)
    if segment_id is None:
        return max(segs, key=lambda s: len(s.points)), plane
    by_id = {s.id: s for s in segs}
    if segment_id not in by_id:
        raise CaptureError(f"{cap.root}: no object {segment_id}; objects: {sorted(by_id)}")
    return by_id[segment_id], plane


def _segment_by_clustering(cap: Capture, cfg: FusionConfig) -> tuple[list[Segment], Plane | None]:
    from scipy.spatial import cKDTree

    plane = estimate_table_plane(cap, cfg)
    if plane is None:
        raise CaptureError(f"{cap.root}: no table plane found and no instance masks given; add "
                           f"frames/<id>.mask.png to say where the objects are")
    pts = np.concatenate([backproject(f.depth, cap.K, f.cam_to_world, stride=2) for f in cap.frames])
    h = pts @ plane.normal + plane.offset
    cand = _o3d_points(canonical_order(np.asarray(
        _o3d_points(pts[h > cfg.above_table]).voxel_down_sample(cfg.voxel_size).points)))
    if len(cand.points) < cfg.min_object_points:
        raise CaptureError(f"{cap.root}: no object above the table plane ({len(cand.points)} points above it, fewer "
                           f"than FusionConfig.min_object_points = {cfg.min_object_points})")
    labels = np.asarray(cand.cluster_dbscan(cfg.cluster_eps, 8))
    cpts = np.asarray(cand.points)
    keep = [lab for lab in range(labels.max() + 1) if (labels == lab).sum() >= cfg.min_object_points // 2]
    if not keep:
        raise CaptureError(f"{cap.root}: no object above the table plane (no cluster of "
                           f"{cfg.min_object_points // 2}+ points)")
    # number the objects from -y to +y, like a person would read the table
    keep.sort(key=lambda lab: cpts[labels == lab, 1].mean())
    relabel = np.zeros(labels.max() + 2, dtype=int)
    for new, lab in enumerate(keep, start=1):
        relabel[lab + 1] = new
    lab_pts = relabel[labels + 1]
    tree = cKDTree(cpts[lab_pts > 0])
    lab_of = lab_pts[lab_pts > 0]
    masks = {i: [] for i in range(1, len(keep) + 1)}
    for f in cap.frames:
        v, u = np.nonzero(f.depth > 0)
        z = f.depth[v, u]
        p = np.stack([(u - cap.K[0, 2]) / cap.K[0, 0] * z, (v - cap.K[1, 2]) / cap.K[1, 1] * z, z], -1)
        p = p @ f.cam_to_world[:3, :3].T + f.cam_to_world[:3, 3]
        dist, j = tree.query(p, distance_upper_bound=2 * cfg.voxel_size)
        hit = np.isfinite(dist) & (p @ plane.normal + plane.offset > cfg.above_table / 2)
        lab_img = np.zeros(f.depth.shape, dtype=np.int32)
        lab_img[v[hit], u[hit]] = lab_of[j[hit]]
        for i in masks:
            masks[i].append(lab_img == i)
    segs = []
    for i, ms in masks.items():
        p = np.concatenate([backproject(f.depth, cap.K, f.cam_to_world, m, stride=2) for f, m in zip(cap.frames, ms)])
        segs.append(Segment(i, ms, p))
    return segs, plane


def tsdf_fuse(cap: Capture, cfg: FusionConfig, masks: list | None = None, progress: bool = False):
    """Fuse the (masked) depth of every frame into a tensor ``VoxelBlockGrid``; returns the grid."""
    import open3d as o3d
    import open3d.core as o3c
    from tqdm import tqdm

    dev = o3c.Device("CPU:0")
    vbg = o3d.t.geometry.VoxelBlockGrid(("tsdf", "weight", "color"), (o3c.float32, o3c.float32, o3c.float32),
                                        ((1), (1), (3)), cfg.voxel_size, 8, 50000, dev)
    K = o3c.Tensor(cap.K, o3c.float64)
    for i, f in enumerate(tqdm(cap.frames, desc="fuse", unit="frame", disable=not progress, leave=False)):
        d = f.depth if masks is None else np.where(masks[i], f.depth, 0.0)
        d = np.ascontiguousarray(d, dtype=np.float32)
        if not np.any(d > 0):
            continue
        depth = o3d.t.geometry.Image(o3c.Tensor(d))
        color = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(f.color, dtype=np.float32) / 255.0))
        ext = o3c.Tensor(np.linalg.inv(f.cam_to_world), o3c.float64)
        blocks = vbg.compute_unique_block_coordinates(depth, K, ext, 1.0, cfg.depth_max, cfg.trunc_voxels)
        vbg.integrate(blocks, depth, color, K, K, ext, 1.0, cfg.depth_max, cfg.trunc_voxels)
    return vbg


def tsdf_mesh(vbg, weight_threshold: float = 1.0):
    """The fused surface as a trimesh (vertex colours 0..255), or None when empty."""
    import trimesh

    m = vbg.extract_triangle_mesh(weight_threshold=weight_threshold).to_legacy()
    if len(m.triangles) == 0:
        return None
    m.compute_vertex_normals()
    # vertices and faces in a fixed order: the grid's parallel hash map lists them differently on each run
    v = np.asarray(m.vertices)
    order = np.lexsort(v.T[::-1])
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    f = rank[np.asarray(m.triangles)]
    f = f[np.lexsort(np.sort(f, 1).T[::-1])]
    colors = np.asarray(m.vertex_colors)
    tm = trimesh.Trimesh(v[order], f, process=False,
                         vertex_colors=(np.clip(colors[order], 0, 1) * 255).astype(np.uint8) if len(colors) else None)
    tm.vertex_normals_o3d = np.asarray(m.vertex_normals)[order]
    return tm


def carve_solid(cap: Capture, seg: Segment, plane: Plane | None, cfg: FusionConfig):
    """Occupancy of the object's box in the table frame. Returns (solid [X, Y, Z] bool, lo (3,),
    T_table_to_world)."""
    T = plane.frame() if plane is not None else np.eye(4)
    Tinv = np.linalg.inv(T)
    vs = cfg.voxel_size
    p_t = seg.points @ Tinv[:3, :3].T + Tinv[:3, 3]
    lo = np.floor(p_t.min(0) / vs) * vs - cfg.pad_voxels * vs
    hi = np.ceil(p_t.max(0) / vs) * vs + cfg.pad_voxels * vs
    if plane is not None:
        lo[2] = 0.0
    solid = carve_grid(cap, T, lo, hi, cfg, what=f"object {seg.id}")
    return (floor_fix(solid, cfg) if plane is not None else solid), lo, T


def floor_fix(solid: np.ndarray, cfg: FusionConfig) -> np.ndarray:
    """Voxels lower than the carving margin cannot be seen free (the table reading lies within the
    margin behind them), so the bottom layer would stay solid everywhere: a bottom voxel is kept
    only where the voxel above it is solid too."""
    out = solid.copy()
    layers = int(np.ceil(cfg.carve_margin_voxels))
    for k in reversed(range(min(layers, out.shape[2] - 1))):
        out[:, :, k] &= out[:, :, k + 1]
    return out


def carve_grid(cap: Capture, T: np.ndarray, lo: np.ndarray, hi: np.ndarray, cfg: FusionConfig,
               what: str = "the region") -> np.ndarray:
    """Space carving of the box [lo, hi] (table frame ``T`` -> world) at ``cfg.voxel_size``:
    True where fewer than ``carve_min_views`` depth readings see past the voxel."""
    vs = cfg.voxel_size
    dims = np.maximum(np.round((hi - lo) / vs).astype(int), 1)
    if np.prod(dims) > 40_000_000:
        raise CaptureError(f"{cap.root}: {what} spans {np.round(hi - lo, 3).tolist()} m, too large to carve "
                           f"at voxel_size {vs} (is the segmentation right?)")
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in dims], indexing="ij"), -1).reshape(-1, 3)
    c_w = (lo + (idx + 0.5) * vs) @ T[:3, :3].T + T[:3, 3]
    return (seen_free(cap, c_w, cfg) < cfg.carve_min_views).reshape(dims)


def seen_free(cap: Capture, pts: np.ndarray, cfg: FusionConfig, stop_at: int | None = None) -> np.ndarray:
    """How many depth readings see past each world point (by ``carve_margin_voxels``). Counting
    stops at ``stop_at`` (default ``carve_min_views``): only points still in doubt are projected."""
    stop_at = cfg.carve_min_views if stop_at is None else stop_at
    votes = np.zeros(len(pts), dtype=np.int16)
    active = np.arange(len(pts))
    margin = cfg.carve_margin_voxels * cfg.voxel_size
    h, w = cap.height, cap.width
    pts32 = np.asarray(pts, np.float32)
    for f in cap.frames:
        if not len(active):
            break
        W2C = np.linalg.inv(f.cam_to_world).astype(np.float32)
        pc = pts32[active] @ W2C[:3, :3].T + W2C[:3, 3]
        z = pc[:, 2]
        ok = z > 1e-3
        zs = np.where(ok, z, 1.0)
        # OpenCV pixel centres on integers: the nearest pixel is the rounded coordinate
        u = np.floor(pc[:, 0] / zs * cap.K[0, 0] + cap.K[0, 2] + 0.5).astype(np.int64)
        v = np.floor(pc[:, 1] / zs * cap.K[1, 1] + cap.K[1, 2] + 0.5).astype(np.int64)
        ok &= (u >= 0) & (u < w) & (v >= 0) & (v < h)
        d = np.zeros(len(z), dtype=np.float32)
        d[ok] = f.depth[v[ok], u[ok]]
        votes[active] += (ok & (d > 0) & (z < d - margin)).astype(np.int16)
        active = active[votes[active] < stop_at]
    return votes


def clean_occupancy(solid: np.ndarray, keep_fraction: float = 0.05) -> np.ndarray:
    """Fill enclosed cavities; drop components smaller than ``keep_fraction`` of the largest."""
    from scipy import ndimage

    lab, n = ndimage.label(solid, structure=np.ones((3, 3, 3)))
    if n == 0:
        return solid
    sizes = ndimage.sum_labels(np.ones_like(lab), lab, index=np.arange(1, n + 1))
    keep = np.zeros(n + 1, dtype=bool)
    keep[1:] = sizes >= keep_fraction * sizes.max()
    return ndimage.binary_fill_holes(keep[lab])


def occupancy_mesh(solid: np.ndarray, lo: np.ndarray, voxel: float, smooth: float = 0.8):
    """Closed mesh (table frame) of an occupancy grid: Gaussian-smoothed, marching cubes at 0.5."""
    import trimesh
    from scipy import ndimage
    from skimage.measure import marching_cubes

    field = np.pad(solid.astype(np.float32), 2)
    if smooth > 0:
        field = ndimage.gaussian_filter(field, smooth)
    verts, faces, _, _ = marching_cubes(field, 0.5, spacing=(voxel,) * 3)
    verts = verts + lo + 0.5 * voxel - 2 * voxel
    m = trimesh.Trimesh(verts, faces[:, ::-1], process=True)
    if m.volume < 0:
        m.invert()
    return m


def snap_to_surface(mesh, surface, max_dist: float, floor: float | None = 0.0):
    """Move vertices of ``mesh`` onto ``surface`` (a mesh with ``vertex_normals_o3d``) along the
    surface normal where it lies within ``max_dist``. Both in the same frame."""
    from scipy.spatial import cKDTree

    if surface is None:
        return mesh
    tree = cKDTree(surface.vertices)
    v = mesh.vertices.copy()
    dist, j = tree.query(v, distance_upper_bound=max_dist)
    hit = np.isfinite(dist)
    n = surface.vertex_normals_o3d[j[hit]]
    step = ((surface.vertices[j[hit]] - v[hit]) * n).sum(-1, keepdims=True)
    v[hit] += step * n
    if floor is not None:
        v[:, 2] = np.maximum(v[:, 2], floor)
    out = mesh.copy()
    out.vertices = v
    return out


def is_closed(mesh) -> bool:
    """Every edge shared by two or more faces (no border): decimation can leave a few edges shared
    by four faces, which CoACD and the volume integral take as they are."""
    import trimesh

    return len(mesh.faces) > 0 and len(trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1)) == 0


def simplify(mesh, face_budget: int):
    """Quadric decimation to ``face_budget`` faces, kept only when it stays closed and keeps its
    volume (within 5 %)."""
    import fast_simplification
    import trimesh

    if len(mesh.faces) <= face_budget:
        return mesh
    ratio = 1.0 - face_budget / len(mesh.faces)
    v, f = fast_simplification.simplify(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64),
                                        target_reduction=ratio)
    out = trimesh.Trimesh(v, f, process=True)
    return out if is_closed(out) and abs(out.volume - mesh.volume) < 0.05 * abs(mesh.volume) else mesh


def colorize(mesh, surface, default=(170, 170, 170, 255)):
    """Vertex colours of ``mesh`` from the nearest vertex of the fused surface."""
    from scipy.spatial import cKDTree

    m = mesh.copy()
    if surface is None or surface.visual.vertex_colors is None:
        m.visual.vertex_colors = np.tile(default, (len(m.vertices), 1)).astype(np.uint8)
        return m
    _, j = cKDTree(surface.vertices).query(m.vertices)
    m.visual.vertex_colors = surface.visual.vertex_colors[j]
    return m


@dataclass
class ObjectReconstruction:
    id: int
    mesh: object  # closed, coloured trimesh in the object frame (table frame shifted to the footprint centre)
    surface: object | None  # the TSDF surface, same frame
    object_to_world: np.ndarray  # 4x4: the package frame in the capture's world frame
    points: np.ndarray  # the segment's world points
    plane: Plane | None


def surface_in(surface_w, Tinv: np.ndarray):
    """A TSDF surface (world) moved into another frame, normals with it."""
    if surface_w is None:
        return None
    out = surface_w.copy()
    out.apply_transform(Tinv)
    out.vertex_normals_o3d = surface_w.vertex_normals_o3d @ Tinv[:3, :3].T
    return out


def solid_mesh(solid: np.ndarray, lo: np.ndarray, cfg: FusionConfig, surface_t=None, floor: float | None = 0.0):
    """Closed mesh of an occupancy grid (table frame): cleaned, meshed, snapped onto the fused
    surface, small islands dropped, simplified to the face budget. None when nothing is left."""
    import trimesh

    solid = clean_occupancy(solid)
    if solid.sum() < 8:
        return None
    mesh_t = occupancy_mesh(solid, lo, cfg.voxel_size)
    mesh_t = snap_to_surface(mesh_t, surface_t, cfg.snap_voxels * cfg.voxel_size, floor)
    parts = mesh_t.split(only_watertight=False)
    if len(parts) > 1:
        vols = [abs(p.volume) for p in parts]
        mesh_t = trimesh.util.concatenate([p for p, v in zip(parts, vols) if v >= 0.05 * max(vols)])
    return simplify(mesh_t, cfg.face_budget)


def reconstruct_object(cap: Capture, seg: Segment, plane: Plane | None, cfg: FusionConfig,
                       progress: bool = False) -> ObjectReconstruction:
    vbg = tsdf_fuse(cap, cfg, seg.masks, progress=progress)
    surface_w = tsdf_mesh(vbg)
    solid, lo, T = carve_solid(cap, seg, plane, cfg)
    surface_t = surface_in(surface_w, np.linalg.inv(T))
    mesh_t = solid_mesh(solid, lo, cfg, surface_t, 0.0 if plane is not None else None)
    if mesh_t is None:
        raise CaptureError(f"{cap.root}: object {seg.id} carves away to nothing (is the depth registered to the "
                           f"camera poses in cameras.json?)")
    # the package frame: table axes, origin at the footprint centre on the table
    b = mesh_t.bounds
    origin = np.array([(b[0, 0] + b[1, 0]) / 2, (b[0, 1] + b[1, 1]) / 2, 0.0 if plane is not None else b[0, 2]])
    shift = np.eye(4)
    shift[:3, 3] = -origin
    mesh_o = mesh_t.copy()
    mesh_o.apply_transform(shift)
    surf_o = surface_in(surface_t, shift)
    mesh_o = colorize(mesh_o, surf_o)
    o2w = T @ np.linalg.inv(shift)
    return ObjectReconstruction(seg.id, mesh_o, surf_o, o2w, seg.points, plane)

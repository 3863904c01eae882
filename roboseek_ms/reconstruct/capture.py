"""Capture folders: what a real RGB-D camera gives, and what ``roboseek capture`` renders.

The folder (DESIGN.md contract)::

    cameras.json              width, height, intrinsics (3x3, pixels, OpenCV: pixel centres on
                              integers), depth_scale (depth units per metre),
                              frames: [{"id", "cam_to_world" (4x4, OpenCV axes)}]
    frames/<id>.color.png     8-bit RGB
    frames/<id>.depth.png     16-bit, 0 = no reading
    frames/<id>.mask.png      optional, 16-bit instance ids (0 = background)

``roboseek capture`` also writes ``ground_truth/`` (the library packages it placed, their poses and
joint states, and the noise-free visible surface of each object) so that reconstructions can be
scored; a user's capture has none.

The synthetic depth follows a RealSense D4xx-style stereo model: the axial noise grows with the
square of depth (sigma_z = c z^2, from the stereo relation sigma_z = z^2 sigma_d / (f b) with a
sub-pixel disparity error; c = 0.0025 / m is a D405/D435 at short range), readings vanish where the
surface is seen at a grazing angle and along depth edges (where the stereo match fails), a few random
dropouts, and depth quantised by ``depth_scale``.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from roboseek_ms.reconstruct.objects import write_library
from roboseek_ms.reconstruct.package import _joint_motion, link_poses, origin_matrix, read_package  # noqa: F401  (package kinematics)
from roboseek_ms.utils.io import atomic_dir, read_json, temp_dir
from roboseek_ms.utils.render_device import require_render_device

# SAPIEN's camera entity frame (x forward, y left, z up) in OpenCV camera axes (x right, y down, z forward)
CV_TO_SAPIEN = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


class CaptureError(ValueError):
    """A capture folder that cannot be used: names the file, the field and the value."""


MEMORY_BUDGET_BYTES = 8 << 30
"""What a capture may take in memory once read (refused with the figures beyond it)."""
BYTES_PER_PIXEL = 16
"""Held per pixel of every frame while reconstructing: colour 3, depth 4 (float metres), the PNG's
2, mask 2, and a boolean mask per object (a few)."""
DEPTH_RANGE_M = (0.05, 10.0)
"""Where an RGB-D camera's median reading of a tabletop scene lies; outside it the depth_scale is
the likelier fault (1 instead of 1000 puts a 0.6 m table at 600 m)."""


@dataclass
class Frame:
    id: str
    color: np.ndarray  # [H, W, 3] uint8
    depth: np.ndarray  # [H, W] float32 metres, 0 = no reading
    cam_to_world: np.ndarray  # [4, 4] OpenCV axes
    mask: np.ndarray | None = None  # [H, W] uint16 instance ids


@dataclass
class Capture:
    root: Path
    width: int
    height: int
    K: np.ndarray
    depth_scale: float
    frames: list[Frame]

    @property
    def has_masks(self) -> bool:
        return all(f.mask is not None for f in self.frames)

    def ground_truth(self) -> dict | None:
        """``ground_truth/scene.json`` of a synthetic capture (package paths made absolute), or None."""
        meta = self.root / "ground_truth" / "scene.json"
        if not meta.exists():
            return None
        data = json.loads(meta.read_text())
        for obj in data["objects"]:
            obj["package"] = str(self.root / "ground_truth" / obj["package"])
        vis = self.root / "ground_truth" / "visible.npz"
        data["visible"] = dict(np.load(vis)) if vis.exists() else {}
        return data


def _read_png(path: Path, what: str, dtype) -> np.ndarray:
    import cv2

    if not path.exists():
        raise CaptureError(f"{path}: missing ({what})")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise CaptureError(f"{path}: not a readable PNG ({what})")
    if img.dtype != dtype:
        raise CaptureError(f"{path}: {what} must be {np.dtype(dtype).name}, got {img.dtype.name}")
    return img


def load_capture(path: str | os.PathLike) -> Capture:
    """Read and check a capture folder; depth becomes float metres."""
    root = Path(path)
    meta = root / "cameras.json"
    if not meta.exists():
        raise CaptureError(f"{meta}: missing (a capture folder holds cameras.json and frames/)")
    data = read_json(meta, CaptureError)
    for key in ("width", "height", "intrinsics", "depth_scale", "frames"):
        if key not in data:
            raise CaptureError(f"{meta}: field {key!r} missing")
    w, h = data["width"], data["height"]
    if not (isinstance(w, int) and isinstance(h, int) and w > 0 and h > 0):
        raise CaptureError(f"{meta}: fields 'width'/'height' must be positive integers, got {w!r}/{h!r}")
    try:
        K = np.asarray(data["intrinsics"], dtype=float)
    except (TypeError, ValueError):
        K = np.zeros(0)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise CaptureError(f"{meta}: field 'intrinsics' must be a 3x3 matrix with positive focal lengths, "
                           f"got {data['intrinsics']!r}")
    if not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0:
        raise CaptureError(f"{meta}: field 'intrinsics' must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]], "
                           f"got {data['intrinsics']!r}")
    for axis, c, size in (("cx = intrinsics[0][2]", K[0, 2], w), ("cy = intrinsics[1][2]", K[1, 2], h)):
        if not -0.5 <= c <= size - 0.5:  # OpenCV: pixel centres on integers, the image spans [-0.5, size - 0.5]
            raise CaptureError(f"{meta}: field 'intrinsics': the principal point {axis} is {c:g}, outside the "
                               f"image [-0.5, {size - 0.5:g}] (width x height {w}x{h})")
    scale = data["depth_scale"]
    if not (isinstance(scale, (int, float)) and math.isfinite(scale) and scale > 0):
        raise CaptureError(f"{meta}: field 'depth_scale' must be > 0 (depth units per metre), got {scale!r}")
    if not isinstance(data["frames"], list) or not data["frames"]:
        raise CaptureError(f"{meta}: field 'frames' must be a non-empty list")
    need = w * h * len(data["frames"]) * BYTES_PER_PIXEL
    if need > MEMORY_BUDGET_BYTES:
        raise CaptureError(f"{meta}: {len(data['frames'])} frames of {w}x{h} would take about {need / 2**30:.1f} GiB "
                           f"to reconstruct, beyond the budget of {MEMORY_BUDGET_BYTES / 2**30:.0f} GiB "
                           f"(capture.MEMORY_BUDGET_BYTES); use fewer or smaller frames")
    frames = []
    for i, fr in enumerate(data["frames"]):
        if "id" not in fr or "cam_to_world" not in fr:
            raise CaptureError(f"{meta}: field frames[{i}] needs 'id' and 'cam_to_world', got keys {sorted(fr)}")
        T = np.asarray(fr["cam_to_world"], dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)) or abs(np.linalg.det(T[:3, :3]) - 1) > 1e-3:
            raise CaptureError(f"{meta}: field frames[{i}].cam_to_world must be a 4x4 rigid transform, "
                               f"got {fr['cam_to_world']!r}")
        fid = str(fr["id"])
        color = _read_png(root / "frames" / f"{fid}.color.png", "colour", np.uint8)
        depth = _read_png(root / "frames" / f"{fid}.depth.png", "16-bit depth", np.uint16)
        color = color[..., :3][..., ::-1].copy() if color.ndim == 3 else np.repeat(color[..., None], 3, -1)
        for name, img in (("color", color), ("depth", depth)):
            if img.shape[:2] != (h, w):
                raise CaptureError(f"{root / 'frames' / f'{fid}.{name}.png'}: size {img.shape[1]}x{img.shape[0]} "
                                   f"differs from cameras.json width x height {w}x{h}")
        mask = None
        mpath = root / "frames" / f"{fid}.mask.png"
        if mpath.exists():
            mask = _read_png(mpath, "16-bit instance mask", np.uint16)
            if mask.shape != (h, w):
                raise CaptureError(f"{mpath}: size {mask.shape[1]}x{mask.shape[0]} differs from {w}x{h}")
        frames.append(Frame(fid, color, depth.astype(np.float32) / float(scale), T, mask))
        readings = frames[-1].depth[frames[-1].depth > 0]
        if not len(readings):
            raise CaptureError(f"{root / 'frames' / f'{fid}.depth.png'}: all zero (no depth readings)")
        median = float(np.median(readings))
        if not DEPTH_RANGE_M[0] <= median <= DEPTH_RANGE_M[1]:
            raise CaptureError(f"{root / 'frames' / f'{fid}.depth.png'}: median reading {median:.4g} m is outside "
                               f"{list(DEPTH_RANGE_M)} m; is {meta} field 'depth_scale' ({scale!r} units per metre) right?")
    if any(f.mask is not None for f in frames):
        missing = [f.id for f in frames if f.mask is None]
        if missing:
            raise CaptureError(f"{root / 'frames'}: masks for some frames only (none for {missing[:5]}); give "
                               f"every frame a <id>.mask.png, or none")
        if not any(np.any(f.mask) for f in frames):
            raise CaptureError(f"{root / 'frames'}: every <id>.mask.png is all zero (no object marked)")
    return Capture(root, w, h, K, float(scale), frames)


def write_capture(out_dir: str | os.PathLike, K, frames: list[Frame], depth_scale: float = 1000.0,
                  extra_dirs: dict[str, Path] | None = None, overwrite: bool = False) -> Path:
    """Write a capture folder atomically (temporary folder, then rename). ``extra_dirs`` are moved in
    under their names (``ground_truth``). An existing folder is replaced only with ``overwrite``."""
    import cv2

    out = Path(out_dir)
    if out.exists() and not overwrite:
        raise FileExistsError(f"capture folder {out} exists (pass --overwrite to replace it)")
    h, w = frames[0].depth.shape
    with atomic_dir(out, overwrite=overwrite) as tmp:
        (tmp / "frames").mkdir()
        meta = {"width": int(w), "height": int(h), "intrinsics": np.asarray(K, float).tolist(),
                "depth_scale": float(depth_scale), "frames": []}
        for f in frames:
            cv2.imwrite(str(tmp / "frames" / f"{f.id}.color.png"), f.color[..., ::-1])
            d = np.clip(np.round(np.nan_to_num(f.depth) * depth_scale), 0, 65535).astype(np.uint16)
            cv2.imwrite(str(tmp / "frames" / f"{f.id}.depth.png"), d)
            if f.mask is not None:
                cv2.imwrite(str(tmp / "frames" / f"{f.id}.mask.png"), f.mask.astype(np.uint16))
            meta["frames"].append({"id": f.id, "cam_to_world": np.asarray(f.cam_to_world, float).tolist()})
        (tmp / "cameras.json").write_text(json.dumps(meta, indent=1))
        for name, src in (extra_dirs or {}).items():
            shutil.move(str(src), tmp / name)
    return out


# ----------------------------------------------------------------------------------------------
# synthetic captures of library objects


@dataclass(frozen=True)
class DepthNoise:
    """RealSense-style depth noise (see the module docstring)."""

    axial_coeff: float = 0.0025
    """sigma_z = axial_coeff * z^2 (metres; 0.9 mm at 0.6 m)."""
    grazing_deg: float = 80.0
    """Readings vanish where the view ray meets the surface beyond this angle from its normal."""
    edge_jump_m: float = 0.015
    """A depth step larger than this between neighbours is an edge; ``edge_px`` pixels around it vanish."""
    edge_px: int = 1
    dropout: float = 0.003
    """Fraction of readings lost at random."""


@dataclass(frozen=True)
class CaptureConfig:
    views: int = 24
    width: int = 640
    height: int = 480
    fovy_deg: float = 55.0
    elevations_deg: tuple[float, ...] = (30.0, 50.0, 70.0)
    """Rings of viewpoints; ``views`` are spread over them evenly."""
    distance: float | None = None
    """Camera distance from the scene centre; None fits the scene in view."""
    depth_scale: float = 1000.0
    depth_max: float = 3.0
    noise: DepthNoise | None = field(default_factory=DepthNoise)
    masks: bool = True
    seed: int = 0

    def __post_init__(self):
        for name in ("views", "width", "height"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"CaptureConfig.{name} (--{name}) must be an integer >= 1, got {value!r}")


@dataclass
class SceneObject:
    """A package placed in the capture scene: a 4x4 pose of its root link and joint values."""

    package: str
    pose: np.ndarray = field(default_factory=lambda: np.eye(4))
    qpos: dict = field(default_factory=dict)


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenCV cam_to_world of a camera at ``eye`` looking at ``target``."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def viewpoints(center, distance: float, views: int, elevations_deg) -> list[np.ndarray]:
    rings = len(elevations_deg)
    out = []
    for r, el in enumerate(elevations_deg):
        n = views // rings + (1 if r < views % rings else 0)
        for i in range(n):
            az = 2 * math.pi * (i + 0.5 * r) / max(n, 1)
            e = math.radians(el)
            eye = np.asarray(center) + distance * np.array([math.cos(e) * math.cos(az), math.cos(e) * math.sin(az), math.sin(e)])
            out.append(look_at(eye, center))
    return out


def apply_depth_noise(depth: np.ndarray, points_cam: np.ndarray, noise: DepthNoise, rng: np.random.Generator) -> np.ndarray:
    """``depth`` [H, W] metres (0 = none), ``points_cam`` [H, W, 3] OpenCV camera coordinates."""
    d = depth.copy()
    valid = d > 0
    # surface normals from neighbouring points; the angle between ray and normal
    dx = np.zeros_like(points_cam)
    dy = np.zeros_like(points_cam)
    dx[:, 1:-1] = points_cam[:, 2:] - points_cam[:, :-2]
    dy[1:-1] = points_cam[2:] - points_cam[:-2]
    n = np.cross(dx, dy)
    nn = np.linalg.norm(n, axis=-1)
    ray = points_cam / np.maximum(np.linalg.norm(points_cam, axis=-1, keepdims=True), 1e-9)
    cos = np.abs((n * ray).sum(-1)) / np.maximum(nn, 1e-12)
    grazing = (nn > 0) & (cos < math.cos(math.radians(noise.grazing_deg)))
    # depth edges: a jump to a neighbour (or a neighbour without reading)
    pad = np.pad(np.where(valid, d, 0.0), 1, mode="edge")
    edge = np.zeros_like(valid)
    for sy, sx in ((0, 1), (2, 1), (1, 0), (1, 2)):
        nb = pad[sy:sy + d.shape[0], sx:sx + d.shape[1]]
        edge |= valid & ((nb <= 0) | (np.abs(nb - d) > noise.edge_jump_m))
    if noise.edge_px > 1:
        import cv2

        edge = cv2.dilate(edge.astype(np.uint8), np.ones((noise.edge_px, noise.edge_px), np.uint8)) > 0
    drop = grazing | edge | (rng.random(d.shape) < noise.dropout)
    d = d + rng.standard_normal(d.shape).astype(np.float32) * (noise.axial_coeff * d * d)
    d[drop | ~valid] = 0.0
    return d


def _add_package_visuals(scene, pkg: dict, poses: dict[str, np.ndarray]) -> list:
    import sapien

    entities = []
    for link in pkg["links"]:
        b = scene.create_actor_builder()
        b.add_visual_from_file(os.path.join(pkg["root"], link["visual"]))
        b.set_initial_pose(sapien.Pose(poses[link["name"]]))
        entities.append(b.build_static(name=f"{pkg['name']}/{link['name']}"))
    return entities


def _table(scene, half=(0.6, 0.6), color=(0.55, 0.42, 0.30, 1.0)):
    import sapien

    b = scene.create_actor_builder()
    b.add_box_visual(half_size=[half[0], half[1], 0.02],
                     material=sapien.render.RenderMaterial(base_color=list(color), roughness=0.8))
    b.set_initial_pose(sapien.Pose([0, 0, -0.02]))
    return b.build_static(name="table")


def make_camera(scene, width: int, height: int, fovy: float, near: float, far: float):
    """A camera with SAPIEN's ``default`` shader whatever the global one is (ManiSkill switches the
    global shader to ``minimal``, which renders no ``Position`` picture)."""
    import sapien

    shader = os.path.join(os.path.dirname(sapien.__file__), "vulkan_shader", "default")
    cam = sapien.render.RenderCameraComponent(width, height, shader)
    cam.set_fovy(fovy, compute_x=True)
    cam.near, cam.far = near, far
    ent = sapien.Entity()
    ent.add_component(cam)
    scene.add_entity(ent)
    return cam


def object_bounds(pkg: dict, poses: dict[str, np.ndarray]) -> np.ndarray:
    import trimesh

    pts = []
    for link in pkg["links"]:
        for rel in link["collision_parts"]:
            v = trimesh.load(os.path.join(pkg["root"], rel), force="mesh").vertices
            pts.append(v @ poses[link["name"]][:3, :3].T + poses[link["name"]][:3, 3])
    pts = np.concatenate(pts)
    return np.stack([pts.min(0), pts.max(0)])


def render_capture(objects: list[SceneObject], out_dir: str | os.PathLike, cfg: CaptureConfig = CaptureConfig(),
                   progress: bool = True, overwrite: bool = False) -> Path:
    """Place ``objects`` on a table in a SAPIEN scene, render ``cfg.views`` RGB-D frames on the CPU
    renderer with the depth-noise model, and write a capture folder with ``ground_truth/`` (an
    existing folder is replaced only with ``overwrite``; refused before anything is rendered)."""
    import sapien
    from tqdm import tqdm


    if Path(out_dir).exists() and not overwrite:
        raise FileExistsError(f"capture folder {out_dir} exists (pass --overwrite to replace it)")
    require_render_device()
    if not objects:
        raise ValueError("render_capture: no objects to place")
    rng = np.random.default_rng(cfg.seed)
    scene = sapien.Scene()
    scene.set_ambient_light([0.45, 0.45, 0.45])
    scene.add_directional_light([0.3, 0.2, -1.0], [0.8, 0.8, 0.78], shadow=False)
    scene.add_directional_light([-0.4, -0.3, -0.6], [0.3, 0.3, 0.32], shadow=False)
    table = _table(scene)
    ids: dict[int, int] = {table.per_scene_id: 0}
    pkgs, bounds, gt_objects = [], [], []
    for i, obj in enumerate(objects, start=1):
        pkg = read_package(obj.package)
        poses = link_poses(pkg, obj.pose, obj.qpos)
        for ent in _add_package_visuals(scene, pkg, poses):
            ids[ent.per_scene_id] = i
        pkgs.append(pkg)
        bounds.append(object_bounds(pkg, poses))
        gt_objects.append({"id": i, "name": pkg["name"], "category": pkg["category"],
                           "package": f"packages/{Path(pkg['root']).name}",
                           "pose": np.asarray(obj.pose, float).tolist(), "qpos": dict(obj.qpos)})
    lo, hi = np.min([b[0] for b in bounds], 0), np.max([b[1] for b in bounds], 0)
    center = (lo + hi) / 2
    fovy = math.radians(cfg.fovy_deg)
    radius = float(np.linalg.norm(hi - lo)) / 2
    distance = cfg.distance or max(0.35, 1.3 * radius / math.tan(fovy / 2) * max(1.0, cfg.height / cfg.width))
    cam = make_camera(scene, cfg.width, cfg.height, fovy, 0.02, cfg.depth_max + 1.0)
    # SAPIEN's matrix puts pixel i's centre at i + 0.5; capture folders follow OpenCV (centres on
    # integers, as calibrated real cameras and open3d's integration take them)
    K = cam.get_intrinsic_matrix().astype(np.float64)
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    lut = np.zeros(max(ids) + 1, dtype=np.uint16)
    for sid, inst in ids.items():
        lut[sid] = inst
    frames, visible = [], {i: [] for i in range(1, len(objects) + 1)}
    views = viewpoints(center, distance, cfg.views, cfg.elevations_deg)
    for k, T_cv in enumerate(tqdm(views, desc="capture", unit="view", disable=not progress)):
        cam.entity.set_pose(sapien.Pose(T_cv @ CV_TO_SAPIEN))
        scene.update_render()
        cam.take_picture()
        rgba = cam.get_picture("Color")
        pos = cam.get_picture("Position")
        seg = cam.get_picture("Segmentation")[..., 1]
        p_cv = pos[..., :3] * np.array([1.0, -1.0, -1.0], dtype=np.float32)  # OpenGL camera -> OpenCV
        depth = np.where((pos[..., 3] < 1) & (p_cv[..., 2] > 0) & (p_cv[..., 2] < cfg.depth_max), p_cv[..., 2], 0.0).astype(np.float32)
        inst = lut[np.minimum(seg, len(lut) - 1)]
        inst[seg >= len(lut)] = 0
        for i in visible:  # noise-free visible surface, world frame
            sel = (inst == i) & (depth > 0)
            if sel.any():
                visible[i].append(p_cv[sel] @ T_cv[:3, :3].T + T_cv[:3, 3])
        noisy = apply_depth_noise(depth, p_cv, cfg.noise, rng) if cfg.noise else depth
        color = np.clip(rgba[..., :3] * 255 + 0.5, 0, 255).astype(np.uint8)
        frames.append(Frame(f"{k:03d}", color, noisy, T_cv, inst if cfg.masks else None))
    out = Path(out_dir)
    gt = temp_dir(out, "gt-")
    try:
        (gt / "packages").mkdir()
        for pkg in pkgs:
            dst = gt / "packages" / Path(pkg["root"]).name
            if not dst.exists():
                shutil.copytree(pkg["root"], dst)
        vis = {}
        for i, chunks in visible.items():
            pts = np.concatenate(chunks) if chunks else np.zeros((0, 3))
            vis[f"object_{i}"] = _voxel_downsample(pts, 0.001).astype(np.float32)
        np.savez_compressed(gt / "visible.npz", **vis)
        (gt / "scene.json").write_text(json.dumps({"objects": gt_objects, "config": _jsonable(asdict(cfg)),
                                                   "table_plane": [0.0, 0.0, 1.0, 0.0]}, indent=1))
        return write_capture(out, K, frames, cfg.depth_scale, extra_dirs={"ground_truth": gt}, overwrite=overwrite)
    finally:
        if gt.exists():
            shutil.rmtree(gt, ignore_errors=True)


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x


def _voxel_downsample(pts: np.ndarray, voxel: float) -> np.ndarray:
    if len(pts) == 0:
        return pts
    keys = np.floor(pts / voxel).astype(np.int64)
    _, idx = np.unique(keys, axis=0, return_index=True)
    return pts[np.sort(idx)]


def library_scene(categories: list[str], seed: int = 0, qpos: dict | None = None, spacing: float = 0.06,
                  library_dir: str | os.PathLike | None = None) -> list[SceneObject]:
    """Library objects in a row along y on the table (ground-truth packages written to
    ``library_dir``, a temporary folder by default)."""

    lib_dir = Path(library_dir or tempfile.mkdtemp(prefix="roboseek-library-"))
    paths = write_library(lib_dir, seed=seed, categories=categories)
    objs, y = [], 0.0
    widths = []
    for c in categories:
        pkg = read_package(paths[c])
        b = object_bounds(pkg, link_poses(pkg))
        widths.append(b)
    total = sum(b[1, 1] - b[0, 1] for b in widths) + spacing * (len(widths) - 1)
    y = -total / 2
    for c, b in zip(categories, widths):
        T = np.eye(4)
        T[0, 3] = -(b[0, 0] + b[1, 0]) / 2
        T[1, 3] = y - b[0, 1]
        y += b[1, 1] - b[0, 1] + spacing
        objs.append(SceneObject(str(paths[c]), T, dict((qpos or {}).get(c, {}))))
    return objs

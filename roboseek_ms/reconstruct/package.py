"""Asset packages: one folder per object, written atomically.

    asset.json              schema, name, category, units (metres), mass / inertia, friction,
                            semantic keypoints, links and joints, provenance
    visual.glb              visual mesh of the root link (``visual_<link>.glb`` for other links)
    collision/part_XXX.obj  convex parts, each one convex shape; every link lists its parts

Keypoints: ``{name: {link, position, orientation?}}`` in the link's frame (orientation wxyz).
Joints (articulated objects): ``{name, type: prismatic|revolute, parent, child, axis,
origin: {xyz, rpy}, limits: [lo, hi], damping, friction}``.
"""

from __future__ import annotations

import functools
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from roboseek_ms.utils.io import atomic_dir, read_json

SCHEMA_VERSION = 1


class AssetPackageError(ValueError):
    """A package that cannot be read: names the file, the field and the value."""


@dataclass
class LinkSpec:
    name: str
    visual_meshes: list  # trimesh.Trimesh with vertex/face colours
    parts: list  # convex trimesh.Trimesh, in the link frame
    mass: float
    com: tuple[float, float, float] = (0.0, 0.0, 0.0)
    inertia: tuple[float, float, float] = (1e-4, 1e-4, 1e-4)  # principal, about the com, axes of the link


@dataclass
class AssetSpec:
    name: str
    category: str
    links: list[LinkSpec]
    keypoints: dict = field(default_factory=dict)
    joints: list = field(default_factory=list)
    friction: tuple[float, float] = (0.8, 0.6)  # static, dynamic
    density: float | None = None
    provenance: dict = field(default_factory=lambda: {"kind": "procedural"})
    extra: dict = field(default_factory=dict)


def _check_finite(path: Path, field_name: str, value, n: int | None = None):
    arr = np.asarray(value, dtype=float)
    if (n is not None and arr.shape != (n,)) or not np.all(np.isfinite(arr)):
        raise AssetPackageError(f"{path}: field {field_name!r} must be {n or ''} finite numbers, got {value!r}")
    return arr


def _check_at_least(path: Path, field_name: str, value, low: float, strict: bool = False) -> float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or value < low or (strict and value == low):
        raise AssetPackageError(f"{path}: field {field_name!r} must be a number {'>' if strict else '>='} {low:g}, "
                                f"got {value!r}")
    return float(value)


def _check_inertia(path: Path, field_name: str, value) -> None:
    """Principal moments (or the diagonal of the tensor in the link frame): each > 0 and none
    larger than the other two together (the triangle inequality every rigid body obeys)."""
    inertia = _check_finite(path, field_name, value, 3)
    if np.any(inertia <= 0):
        raise AssetPackageError(f"{path}: field {field_name!r} must be 3 positive moments (positive definite), "
                                f"got {value!r}")
    if np.any(2 * inertia > inertia.sum() * (1 + 1e-6) + 1e-12):
        raise AssetPackageError(f"{path}: field {field_name!r} is {value!r}: one moment exceeds the sum of the other "
                                f"two, which no rigid body has")


def _collision_part_problem(file: Path) -> str | None:
    """Why ``file`` is no closed convex mesh with volume, or None (cached by path and mtime)."""
    st = file.stat()
    return _part_problem(str(file), st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=4096)
def _part_problem(file: str, _mtime_ns: int, _size: int) -> str | None:
    import trimesh

    try:
        mesh = trimesh.load(file, force="mesh", process=True)
    except Exception as e:  # a file trimesh cannot parse
        return f"cannot be read as a mesh ({type(e).__name__}: {e})"
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) < 4:
        return f"holds {len(getattr(mesh, 'faces', []))} faces; a convex part needs at least 4"
    if not np.all(np.isfinite(mesh.vertices)):
        return "holds vertices that are not finite"
    if not mesh.is_watertight:
        return "is not closed (not watertight)"
    try:
        hull = mesh.convex_hull.volume
    except Exception:  # qhull: flat or degenerate
        return "is flat or degenerate (no convex hull with volume)"
    if not mesh.volume > 1e-12 or hull <= 0:
        return f"encloses no volume ({mesh.volume:.3g} m^3)"
    if mesh.volume < 0.99 * hull:
        return f"is not convex (volume {mesh.volume:.3g} m^3, its convex hull's {hull:.3g} m^3)"
    return None


def _with_material(mesh):
    """A mesh of one colour gets it as a PBR base colour: SAPIEN's renderer shows glTF materials,
    not vertex or face colours. Meshes with many colours (reconstructions) keep their vertex
    colours for other viewers."""
    import trimesh

    vis = getattr(mesh, "visual", None)
    if not isinstance(vis, trimesh.visual.ColorVisuals) or not vis.defined:
        return mesh
    colors = np.asarray(vis.face_colors)
    if len(colors) and np.all(colors == colors[0]):
        out = mesh.copy()
        out.visual = trimesh.visual.TextureVisuals(material=trimesh.visual.material.PBRMaterial(
            baseColorFactor=[int(c) for c in colors[0]], metallicFactor=0.0, roughnessFactor=0.7, alphaMode="OPAQUE"))
        return out
    return mesh


def write_package(spec: AssetSpec, out_dir: str | os.PathLike, overwrite: bool = False) -> Path:
    """Write ``spec`` as a package folder at ``out_dir`` (temporary folder, then rename)."""
    import trimesh

    out = Path(out_dir)
    if out.exists() and not overwrite:
        raise FileExistsError(f"asset package {out} exists (pass --overwrite to replace it)")
    if not spec.links:
        raise AssetPackageError(f"{out}: an asset needs at least one link")
    with atomic_dir(out, overwrite=overwrite) as tmp:
        (tmp / "collision").mkdir()
        links_json, k = [], 0
        for i, link in enumerate(spec.links):
            visual = "visual.glb" if i == 0 else f"visual_{link.name}.glb"
            scene = trimesh.Scene()
            for j, m in enumerate(link.visual_meshes):
                scene.add_geometry(_with_material(m), node_name=f"{link.name}_{j}")
            scene.export(tmp / visual)
            parts = []
            for part in link.parts:
                if len(part.faces) < 4:
                    raise AssetPackageError(f"{out}: link {link.name!r}: a convex part with {len(part.faces)} faces")
                rel = f"collision/part_{k:03d}.obj"
                part.export(tmp / rel)
                parts.append(rel)
                k += 1
            links_json.append({"name": link.name, "visual": visual, "collision_parts": parts,
                               "mass": float(link.mass), "com": [float(x) for x in link.com],
                               "inertia": [float(x) for x in link.inertia]})
        data = {
            "schema_version": SCHEMA_VERSION, "name": spec.name, "category": spec.category, "units": "m",
            "mass": float(sum(lk.mass for lk in spec.links)), "density": spec.density,
            "friction": {"static": spec.friction[0], "dynamic": spec.friction[1]},
            "keypoints": spec.keypoints, "links": links_json, "joints": spec.joints,
            "provenance": spec.provenance, **spec.extra,
        }
        (tmp / "asset.json").write_text(json.dumps(data, indent=2))
        read_package(tmp)  # validate what was written before it becomes visible
    return out


def read_package(path: str | os.PathLike) -> dict:
    """Load and validate ``asset.json``; paths in it become absolute."""
    root = Path(path)
    meta = root / "asset.json"
    data = read_json(meta, AssetPackageError)
    for key in ("schema_version", "name", "category", "units", "links", "keypoints", "provenance"):
        if key not in data:
            raise AssetPackageError(f"{meta}: field {key!r} missing")
    if data["schema_version"] != SCHEMA_VERSION:
        raise AssetPackageError(f"{meta}: field 'schema_version' is {data['schema_version']!r}, expected {SCHEMA_VERSION}")
    if data["units"] != "m":
        raise AssetPackageError(f"{meta}: field 'units' is {data['units']!r}, expected 'm'")
    names = set()
    for i, link in enumerate(data["links"]):
        where = f"links[{i}]"
        for key in ("name", "visual", "collision_parts", "mass"):
            if key not in link:
                raise AssetPackageError(f"{meta}: field {where}.{key} missing")
        if not (isinstance(link["mass"], (int, float)) and math.isfinite(link["mass"]) and link["mass"] > 0):
            raise AssetPackageError(f"{meta}: field {where}.mass must be > 0, got {link['mass']!r}")
        for rel in [link["visual"], *link["collision_parts"]]:
            if not (root / rel).exists():
                raise AssetPackageError(f"{meta}: field {where} names {rel!r}, which is not in the package")
        if not link["collision_parts"]:
            raise AssetPackageError(f"{meta}: field {where}.collision_parts is empty; a link needs a convex part")
        for rel in link["collision_parts"]:
            problem = _collision_part_problem(root / rel)
            if problem:
                raise AssetPackageError(f"{root / rel}: collision part of {where} {problem}")
        _check_finite(meta, f"{where}.com", link.get("com", [0, 0, 0]), 3)
        if "inertia" in link:
            _check_inertia(meta, f"{where}.inertia", link["inertia"])
        names.add(link["name"])
    for name, kp in data["keypoints"].items():
        if kp.get("link") not in names:
            raise AssetPackageError(f"{meta}: field keypoints.{name}.link is {kp.get('link')!r}; links: {sorted(names)}")
        _check_finite(meta, f"keypoints.{name}.position", kp.get("position"), 3)
        if kp.get("orientation") is not None:
            _check_finite(meta, f"keypoints.{name}.orientation", kp["orientation"], 4)
    friction = data.get("friction", {"static": 0.8, "dynamic": 0.6})
    if not isinstance(friction, dict) or set(friction) != {"static", "dynamic"}:
        raise AssetPackageError(f"{meta}: field 'friction' must be {{static, dynamic}}, got {friction!r}")
    for k in ("static", "dynamic"):
        _check_at_least(meta, f"friction.{k}", friction[k], 0.0)
    for i, j in enumerate(data.get("joints", [])):
        if not isinstance(j.get("name"), str) or not j["name"]:
            raise AssetPackageError(f"{meta}: field joints[{i}].name missing")
        if j.get("type") not in ("prismatic", "revolute"):
            raise AssetPackageError(f"{meta}: field joints[{i}].type is {j.get('type')!r}; valid: prismatic, revolute")
        for end in ("parent", "child"):
            if j.get(end) not in names:
                raise AssetPackageError(f"{meta}: field joints[{i}].{end} is {j.get(end)!r}; links: {sorted(names)}")
        lo, hi = _check_finite(meta, f"joints[{i}].limits", j.get("limits"), 2)
        if lo > hi:
            raise AssetPackageError(f"{meta}: field joints[{i}].limits is {j['limits']!r} (lower > upper)")
        axis = _check_finite(meta, f"joints[{i}].axis", j.get("axis"), 3)
        norm = float(np.linalg.norm(axis))
        if norm < 1e-6:
            raise AssetPackageError(f"{meta}: field joints[{i}].axis is {j['axis']!r}: a zero axis has no direction")
        j["axis"] = (axis / norm).tolist()  # unit, as the loader and the kinematics take it
        origin = j.get("origin")
        if not isinstance(origin, dict) or "xyz" not in origin:
            raise AssetPackageError(f"{meta}: field joints[{i}].origin missing or without 'xyz' (expected "
                                    f"{{'xyz': [x, y, z], 'rpy': [r, p, y]}} in the parent link's frame), got {origin!r}")
        _check_finite(meta, f"joints[{i}].origin.xyz", origin["xyz"], 3)
        _check_finite(meta, f"joints[{i}].origin.rpy", origin.get("rpy", [0, 0, 0]), 3)
        for k in ("damping", "friction"):
            _check_at_least(meta, f"joints[{i}].{k}", j.get(k, 0.0), 0.0)
    data["root"] = str(root.resolve())
    return data


# ---------------------------------------------------------------------- package kinematics
def _joint_motion(j: dict, q: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    axis = np.asarray(j["axis"], float)
    axis = axis / np.linalg.norm(axis)
    M = np.eye(4)
    if j["type"] == "prismatic":
        M[:3, 3] = axis * q
    else:
        M[:3, :3] = Rotation.from_rotvec(axis * q).as_matrix()
    return M


def origin_matrix(origin: dict) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", origin.get("rpy", [0, 0, 0])).as_matrix()
    T[:3, 3] = origin["xyz"]
    return T


def link_poses(pkg: dict, root_pose=None, qpos: dict | None = None) -> dict[str, np.ndarray]:
    """World pose (4x4) of every link of a package (dict from ``read_package``) at joint values
    ``qpos`` (missing joints at 0). The child's frame is the joint origin frame moved by the joint,
    as the loader builds it."""
    qpos = qpos or {}
    names = {j["name"] for j in pkg.get("joints", [])}
    unknown = set(qpos) - names
    if unknown:
        raise KeyError(f"{pkg['root']}: no joint {sorted(unknown)}; joints: {sorted(names)}")
    poses = {pkg["links"][0]["name"]: np.eye(4) if root_pose is None else np.asarray(root_pose, float)}
    pending = list(pkg.get("joints", []))
    while pending:
        j = next((j for j in pending if j["parent"] in poses), None)
        if j is None:
            raise ValueError(f"{pkg['root']}: links not connected by joints")
        pending.remove(j)
        poses[j["child"]] = poses[j["parent"]] @ origin_matrix(j["origin"]) @ _joint_motion(j, qpos.get(j["name"], 0.0))
    return poses

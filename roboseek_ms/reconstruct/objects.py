"""The proxy-real object library: procedural, seeded, parameterised ground-truth objects.

Each object is built from convex pieces, so its exact convex decomposition comes with it; sizes
follow the real things. ``make_object(category, seed)`` returns an :class:`AssetSpec`;
``write_library(out_dir)`` writes every category as an asset package (provenance: procedural).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import trimesh

from roboseek_ms.reconstruct.package import AssetSpec, LinkSpec, write_package

DOWN_QUAT = [0.0, 1.0, 0.0, 0.0]  # a top-down grasp: TCP z pointing down, fingers closing along y


def _colored(mesh: trimesh.Trimesh, rgba) -> trimesh.Trimesh:
    m = mesh.copy()
    m.visual = trimesh.visual.ColorVisuals(m, face_colors=np.tile(np.asarray(rgba) * 255, (len(m.faces), 1)).astype(np.uint8))
    return m


def _box(center, extents) -> trimesh.Trimesh:
    m = trimesh.creation.box(extents=extents)
    m.apply_translation(center)
    return m


def _mass_props(parts: list[trimesh.Trimesh], mass: float):
    """Centre of mass and principal inertia (axes of the link) of the union of convex parts with
    total ``mass`` (uniform density)."""
    vols = np.array([p.volume for p in parts])
    density = mass / vols.sum()
    com = sum(p.center_mass * v for p, v in zip(parts, vols)) / vols.sum()
    inertia = np.zeros((3, 3))
    for p, v in zip(parts, vols):
        m = density * v
        d = p.center_mass - com
        inertia += p.moment_inertia * density + m * (np.dot(d, d) * np.eye(3) - np.outer(d, d))
    return tuple(com), tuple(np.maximum(np.diag(inertia), 1e-7))


def _link(name, parts, mass, rgba=None, visual_parts=None) -> LinkSpec:
    com, inertia = _mass_props(parts, mass)
    vis = visual_parts or [_colored(p, rgba) for p in parts]
    return LinkSpec(name=name, visual_meshes=vis, parts=parts, mass=mass, com=com, inertia=inertia)


def banana(seed: int = 0) -> AssetSpec:
    rng = np.random.default_rng(seed)
    length = rng.uniform(0.17, 0.20)
    radius = rng.uniform(0.016, 0.019)
    bend = rng.uniform(0.25, 0.4)  # radians of arc
    n = 6
    # an arc in the xz plane, lying on the table: centre line from -L/2 to L/2
    R = length / bend
    angles = np.linspace(-bend / 2, bend / 2, n + 1)
    pts = np.stack([R * np.sin(angles), np.zeros_like(angles), R * (1 - np.cos(angles))], -1)
    pts[:, 2] -= pts[:, 2].min()
    taper = radius * (1 - 0.45 * np.abs(np.linspace(-1, 1, n + 1)) ** 2)
    parts = []
    for i in range(n):
        s0 = trimesh.creation.icosphere(2, taper[i])
        s0.apply_translation(pts[i])
        s1 = trimesh.creation.icosphere(2, taper[i + 1])
        s1.apply_translation(pts[i + 1])
        parts.append(trimesh.util.concatenate([s0, s1]).convex_hull)
    # the banana rests on its outer curve: lift so that the lowest point is at z = 0
    lift = -min(p.bounds[0, 2] for p in parts)
    for p in parts:
        p.apply_translation([0, 0, lift])
    mid = pts[n // 2] + [0, 0, lift]
    kp = {"grasp": {"link": "banana", "position": [float(mid[0]), 0.0, float(mid[2])], "orientation": DOWN_QUAT}}
    return AssetSpec(f"banana_{seed}", "banana", [_link("banana", parts, 0.12, (0.95, 0.85, 0.2, 1))],
                     keypoints=kp, friction=(0.9, 0.7), provenance={"kind": "procedural", "seed": seed})


def bread(seed: int = 0) -> AssetSpec:
    rng = np.random.default_rng(seed)
    lx, ly, lz = rng.uniform(0.12, 0.15), rng.uniform(0.07, 0.08), rng.uniform(0.05, 0.06)
    body = _box([0, 0, lz * 0.4], [lx, ly, lz * 0.8])
    top = trimesh.creation.cylinder(radius=ly / 2, height=lx, sections=24)
    top.apply_transform(trimesh.transformations.rotation_matrix(math.pi / 2, [0, 1, 0]))
    top.apply_scale([1, 1, 0.5])
    top.apply_translation([0, 0, lz * 0.8])
    parts = [body, top.convex_hull]
    kp = {"grasp": {"link": "bread", "position": [0.0, 0.0, float(lz * 0.8 + ly / 4)], "orientation": DOWN_QUAT}}
    return AssetSpec(f"bread_{seed}", "bread", [_link("bread", parts, 0.15, (0.82, 0.58, 0.3, 1))], keypoints=kp,
                     friction=(1.0, 0.8), provenance={"kind": "procedural", "seed": seed})


def _ring(radius, wall, height, z0, segments) -> list[trimesh.Trimesh]:
    parts = []
    for i in range(segments):
        a0, a1 = 2 * math.pi * i / segments, 2 * math.pi * (i + 1) / segments
        pts = []
        for a in (a0, a1):
            for r in (radius - wall, radius):
                for z in (z0, z0 + height):
                    pts.append([r * math.cos(a), r * math.sin(a), z])
        parts.append(trimesh.convex.convex_hull(np.array(pts)))
    return parts


def cup(seed: int = 0) -> AssetSpec:
    rng = np.random.default_rng(seed)
    r, h = rng.uniform(0.037, 0.043), rng.uniform(0.085, 0.1)
    wall = 0.004
    bottom = trimesh.creation.cylinder(radius=r, height=0.006, sections=24)
    bottom.apply_translation([0, 0, 0.003])
    parts = [bottom] + _ring(r, wall, h - 0.006, 0.006, 12)
    kp = {"grasp": {"link": "cup", "position": [0.0, 0.0, float(h * 0.6)], "orientation": [0.5, 0.5, 0.5, 0.5]},
          "rim": {"link": "cup", "position": [float(r), 0.0, float(h)]}}
    return AssetSpec(f"cup_{seed}", "cup", [_link("cup", parts, 0.2, (0.9, 0.92, 0.95, 1))], keypoints=kp,
                     provenance={"kind": "procedural", "seed": seed})


def drawer_cabinet(seed: int = 0) -> AssetSpec:
    """A box carcass open at the front (-x, facing the robot) with a sliding drawer and handle."""
    rng = np.random.default_rng(seed)
    D, W, H = rng.uniform(0.32, 0.36), rng.uniform(0.38, 0.42), rng.uniform(0.18, 0.22)
    t = 0.012  # board thickness
    gap = 0.004
    carcass = [
        _box([0, 0, t / 2], [D, W, t]),  # bottom
        _box([0, 0, H - t / 2], [D, W, t]),  # top
        _box([0, -W / 2 + t / 2, H / 2], [D, t, H]),  # sides
        _box([0, W / 2 - t / 2, H / 2], [D, t, H]),
        _box([D / 2 - t / 2, 0, H / 2], [t, W, H]),  # back
    ]
    dd, dw, dh = D - 2 * t - gap, W - 2 * t - 2 * gap, H - 2 * t - 2 * gap
    # drawer frame: origin at the drawer's front face centre when closed
    x0 = -D / 2
    drawer = [
        _box([dd / 2, 0, -dh / 2 + t / 2], [dd, dw, t]),  # tray bottom
        _box([t / 2, 0, 0], [t, W - 2 * gap, H - 2 * gap]),  # front panel (covers the opening)
        _box([dd - t / 2, 0, -dh / 2 + dh * 0.35], [t, dw, dh * 0.7]),  # back
        _box([dd / 2, -dw / 2 + t / 2, -dh / 2 + dh * 0.35], [dd, t, dh * 0.7]),  # sides
        _box([dd / 2, dw / 2 - t / 2, -dh / 2 + dh * 0.35], [dd, t, dh * 0.7]),
    ]
    handle_len, handle_off = 0.12, 0.03
    handle = [
        _box([-handle_off, 0, 0], [0.012, handle_len, 0.012]),  # the bar
        _box([-handle_off / 2, -handle_len / 2 + 0.006, 0], [handle_off, 0.012, 0.012]),  # posts
        _box([-handle_off / 2, handle_len / 2 - 0.006, 0], [handle_off, 0.012, 0.012]),
    ]
    wood, dark = (0.62, 0.45, 0.3, 1), (0.2, 0.2, 0.22, 1)
    drawer_vis = [_colored(p, wood) for p in drawer] + [_colored(p, dark) for p in handle]
    travel = dd * 0.8
    links = [_link("carcass", carcass, 6.0, wood), _link("drawer", drawer + handle, 1.2, visual_parts=drawer_vis)]
    joints = [{"name": "drawer_joint", "type": "prismatic", "parent": "carcass", "child": "drawer",
               "axis": [-1.0, 0.0, 0.0], "origin": {"xyz": [x0, 0.0, H / 2], "rpy": [0.0, 0.0, 0.0]},
               "limits": [0.0, float(travel)], "damping": 2.0, "friction": 0.5}]
    # grasp the bar from the front: approach along +x (TCP z), fingers closing along z
    kp = {
        "handle": {"link": "drawer", "position": [-handle_off, 0.0, 0.0], "orientation": [0.5, 0.5, 0.5, 0.5]},
        "inside": {"link": "drawer", "position": [float(dd / 2), 0.0, float(-dh / 2 + t + 0.03)], "orientation": DOWN_QUAT},
    }
    return AssetSpec(f"drawer_cabinet_{seed}", "drawer_cabinet", links, keypoints=kp, joints=joints,
                     friction=(0.6, 0.5), provenance={"kind": "procedural", "seed": seed},
                     extra={"size": [float(D), float(W), float(H)]})


def bowl(seed: int = 0) -> AssetSpec:
    rng = np.random.default_rng(seed)
    r, h = rng.uniform(0.07, 0.08), rng.uniform(0.05, 0.06)
    base = trimesh.creation.cylinder(radius=r * 0.5, height=0.008, sections=24)
    base.apply_translation([0, 0, 0.004])
    parts = [base]
    # a flared wall: rings of slanted segments from the base radius out to r
    for k in range(2):
        z0, z1 = 0.008 + k * (h - 0.008) / 2, 0.008 + (k + 1) * (h - 0.008) / 2
        r0, r1 = r * (0.5 + 0.25 * k), r * (0.75 + 0.25 * k)
        for i in range(12):
            a0, a1 = 2 * math.pi * i / 12, 2 * math.pi * (i + 1) / 12
            pts = [[rr * math.cos(a), rr * math.sin(a), z] for a in (a0, a1)
                   for rr, z in ((r0 - 0.004, z0), (r0, z0), (r1 - 0.004, z1), (r1, z1))]
            parts.append(trimesh.convex.convex_hull(np.array(pts)))
    kp = {"inside": {"link": "bowl", "position": [0.0, 0.0, float(h * 0.6)], "orientation": DOWN_QUAT},
          "rim": {"link": "bowl", "position": [float(r), 0.0, float(h)]}}
    return AssetSpec(f"bowl_{seed}", "bowl", [_link("bowl", parts, 0.3, (0.85, 0.88, 0.9, 1))], keypoints=kp,
                     provenance={"kind": "procedural", "seed": seed})


def plate(seed: int = 0) -> AssetSpec:
    rng = np.random.default_rng(seed)
    r = rng.uniform(0.11, 0.13)
    disk = trimesh.creation.cylinder(radius=r * 0.8, height=0.008, sections=32)
    disk.apply_translation([0, 0, 0.004])
    parts = [disk]
    for i in range(12):
        a0, a1 = 2 * math.pi * i / 12, 2 * math.pi * (i + 1) / 12
        pts = [[rr * math.cos(a), rr * math.sin(a), z] for a in (a0, a1)
               for rr, z in ((r * 0.8, 0.0), (r * 0.8, 0.008), (r, 0.015), (r, 0.02))]
        parts.append(trimesh.convex.convex_hull(np.array(pts)))
    kp = {"center": {"link": "plate", "position": [0.0, 0.0, 0.02], "orientation": DOWN_QUAT}}
    return AssetSpec(f"plate_{seed}", "plate", [_link("plate", parts, 0.4, (0.95, 0.95, 0.95, 1))], keypoints=kp,
                     provenance={"kind": "procedural", "seed": seed})


def milk_carton(seed: int = 0) -> AssetSpec:
    rng = np.random.default_rng(seed)
    a, h = rng.uniform(0.065, 0.075), rng.uniform(0.19, 0.21)
    body = _box([0, 0, h * 0.4], [a, a, h * 0.8])
    roof = trimesh.convex.convex_hull(np.array([[x, y, h * 0.8] for x in (-a / 2, a / 2) for y in (-a / 2, a / 2)]
                                               + [[x, 0.0, h] for x in (-a / 2, a / 2)]))
    parts = [body, roof]
    kp = {"grasp": {"link": "milk_carton", "position": [0.0, 0.0, float(h * 0.5)], "orientation": [0.5, 0.5, 0.5, 0.5]},
          "spout": {"link": "milk_carton", "position": [float(a / 2), 0.0, float(h * 0.9)]}}
    return AssetSpec(f"milk_carton_{seed}", "milk_carton", [_link("milk_carton", parts, 1.0, (0.95, 0.95, 0.98, 1))],
                     keypoints=kp, provenance={"kind": "procedural", "seed": seed})


def onigiri(seed: int = 0) -> AssetSpec:
    rng = np.random.default_rng(seed)
    s, t = rng.uniform(0.075, 0.085), rng.uniform(0.03, 0.035)
    pts = [[y * 0.0 + x, y, z] for x in (-t / 2, t / 2)
           for y, z in ((-s / 2, 0.0), (s / 2, 0.0), (0.0, s * 0.87))]
    tri = trimesh.convex.convex_hull(np.array(pts))
    kp = {"grasp": {"link": "onigiri", "position": [0.0, 0.0, float(s * 0.45)], "orientation": [0.5, 0.5, 0.5, 0.5]}}
    return AssetSpec(f"onigiri_{seed}", "onigiri", [_link("onigiri", [tri], 0.11, (0.97, 0.97, 0.95, 1))],
                     keypoints=kp, provenance={"kind": "procedural", "seed": seed})


LIBRARY: dict[str, Callable[[int], AssetSpec]] = {
    "banana": banana, "bread": bread, "cup": cup, "bowl": bowl, "plate": plate, "milk_carton": milk_carton,
    "onigiri": onigiri, "drawer_cabinet": drawer_cabinet,
}


def make_object(category: str, seed: int = 0) -> AssetSpec:
    if category not in LIBRARY:
        raise KeyError(f"unknown object category {category!r}; valid: {sorted(LIBRARY)}")
    return LIBRARY[category](seed)


def write_library(out_dir: str | Path, seed: int = 0, categories=None, overwrite: bool = True) -> dict[str, Path]:
    out = Path(out_dir)
    return {c: write_package(make_object(c, seed), out / f"{c}_{seed}", overwrite=overwrite)
            for c in (categories or LIBRARY)}

"""Building blocks of the procedural object library: convex pieces, their mass properties, links.

Every piece is convex, so an object made of them comes with its exact convex decomposition.
"""

from __future__ import annotations

import math

import numpy as np
import trimesh

from roboseek_ms.reconstruct.package import LinkSpec

DOWN_QUAT = [0.0, 1.0, 0.0, 0.0]  # a top-down grasp: TCP z pointing down, fingers closing along y
FRONT_QUAT = [0.5, 0.5, 0.5, 0.5]  # approach along +x (from the robot), fingers closing along z
FRONT_QUAT_Y = [math.sqrt(0.5), 0.0, math.sqrt(0.5), 0.0]  # approach along +x, fingers closing along y


def colored(mesh: trimesh.Trimesh, rgba) -> trimesh.Trimesh:
    m = mesh.copy()
    m.visual = trimesh.visual.ColorVisuals(m, face_colors=np.tile(np.asarray(rgba) * 255, (len(m.faces), 1)).astype(np.uint8))
    return m


def box(center, extents) -> trimesh.Trimesh:
    m = trimesh.creation.box(extents=extents)
    m.apply_translation(center)
    return m


def mass_props(parts: list[trimesh.Trimesh], mass: float):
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
    return tuple(com), tuple(np.maximum(np.diag(inertia), 1e-10))  # granular pieces: ~1e-9


def link(name, parts, mass, rgba=None, visual_parts=None) -> LinkSpec:
    com, inertia = mass_props(parts, mass)
    vis = visual_parts or [colored(p, rgba) for p in parts]
    return LinkSpec(name=name, visual_meshes=vis, parts=parts, mass=mass, com=com, inertia=inertia)


def ring(radius, wall, height, z0, segments) -> list[trimesh.Trimesh]:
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


def hull(points) -> trimesh.Trimesh:
    return trimesh.convex.convex_hull(np.asarray(points, dtype=float))


def slab_x(stations) -> trimesh.Trimesh:
    """The convex hull of rectangles across x: ``stations`` = [(x, width along y, z_bottom, thickness)]."""
    return hull([[x, sy * w / 2, z] for x, w, zb, th in stations for sy in (-1, 1) for z in (zb, zb + th)])


def feet(D, W, h, inset=0.03, size=0.03) -> list[trimesh.Trimesh]:
    return [box([sx * (D / 2 - inset), sy * (W / 2 - inset), h / 2], [size, size, h]) for sx in (-1, 1) for sy in (-1, 1)]


def handle_bar(along: str, length: float, off: float, at) -> list[trimesh.Trimesh]:
    """A bar handle ``off`` in front (-x) of a door face at x = 0: the bar along y or z, centred at
    ``at`` (y, z), and two posts back to the face."""
    y, z = at
    s, b = 0.012, np.array([-off, y, z])
    ext, step = ([s, length, s], [0, 1, 0]) if along == "y" else ([s, s, length], [0, 0, 1])
    posts = [box(b + [off / 2, 0, 0] + np.multiply(step, k * (length / 2 - s / 2)), [off, s, s]) for k in (-1, 1)]
    return [box(b, ext)] + posts


def open_box(D, W, H, foot, t) -> list[trimesh.Trimesh]:
    """A carcass open at the front (-x): floor, top, two sides and the back, boards ``t`` thick,
    from ``foot`` up to ``H``, ``D`` deep and ``W`` wide."""
    zc = (foot + H) / 2
    return [
        box([0, 0, foot + t / 2], [D, W, t]),  # floor
        box([0, 0, H - t / 2], [D, W, t]),  # top
        box([0, -W / 2 + t / 2, zc], [D, t, H - foot]),  # sides
        box([0, W / 2 - t / 2, zc], [D, t, H - foot]),
        box([D / 2 - t / 2, 0, zc], [t, W, H - foot]),  # back
    ]

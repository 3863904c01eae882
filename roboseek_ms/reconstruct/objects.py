"""The proxy-real object library: procedural, seeded, parameterised ground-truth objects.

Each object is built from convex pieces, so its exact convex decomposition comes with it; sizes
follow the real things. ``make_object(category, seed)`` returns an :class:`AssetSpec`;
``write_library(out_dir)`` writes every category as an asset package (provenance: procedural).
Articulated objects (drawer cabinet, oven, microwave) face the robot at -x. Granular fills
(``cereal``, ``food``) are one small piece each, with ``extra["granular"]`` giving how many to
pour and their bounding radius; :func:`granular_positions` lays such a fill out in a container.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import trimesh

from roboseek_ms.reconstruct.appliances import drawer_cabinet, grill, microwave, oven
from roboseek_ms.reconstruct.package import AssetSpec, write_package
from roboseek_ms.reconstruct.shapes import DOWN_QUAT, FRONT_QUAT_Y, box, colored, hull, link, mass_props, ring, slab_x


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
    return AssetSpec(f"banana_{seed}", "banana", [link("banana", parts, 0.12, (0.95, 0.85, 0.2, 1))],
                     keypoints=kp, friction=(0.9, 0.7), provenance={"kind": "procedural", "seed": seed})


def bread(seed: int = 0) -> AssetSpec:
    rng = np.random.default_rng(seed)
    lx, ly, lz = rng.uniform(0.12, 0.15), rng.uniform(0.07, 0.08), rng.uniform(0.05, 0.06)
    body = box([0, 0, lz * 0.4], [lx, ly, lz * 0.8])
    top = trimesh.creation.cylinder(radius=ly / 2, height=lx, sections=24)
    top.apply_transform(trimesh.transformations.rotation_matrix(math.pi / 2, [0, 1, 0]))
    top.apply_scale([1, 1, 0.5])
    top.apply_translation([0, 0, lz * 0.8])
    parts = [body, top.convex_hull]
    kp = {"grasp": {"link": "bread", "position": [0.0, 0.0, float(lz * 0.8 + ly / 4)], "orientation": DOWN_QUAT}}
    return AssetSpec(f"bread_{seed}", "bread", [link("bread", parts, 0.15, (0.82, 0.58, 0.3, 1))], keypoints=kp,
                     friction=(1.0, 0.8), provenance={"kind": "procedural", "seed": seed})


def cup(seed: int = 0) -> AssetSpec:
    """A cup, 64-72 mm across (the 2F-85's 85 mm stroke closes across it with room to spare), its
    ``grasp`` from the side at 60 % of its height, the fingers closing across the diameter
    (level), and a ``rim`` point."""
    rng = np.random.default_rng(seed)
    r, h = rng.uniform(0.032, 0.036), rng.uniform(0.085, 0.1)
    wall = 0.004
    bottom = trimesh.creation.cylinder(radius=r, height=0.006, sections=24)
    bottom.apply_translation([0, 0, 0.003])
    parts = [bottom] + ring(r, wall, h - 0.006, 0.006, 12)
    kp = {"grasp": {"link": "cup", "position": [0.0, 0.0, float(h * 0.6)], "orientation": FRONT_QUAT_Y},
          "rim": {"link": "cup", "position": [float(r), 0.0, float(h)]}}
    return AssetSpec(f"cup_{seed}", "cup", [link("cup", parts, 0.2, (0.9, 0.92, 0.95, 1))], keypoints=kp,
                     provenance={"kind": "procedural", "seed": seed})


def bowl(seed: int = 0) -> AssetSpec:
    return _bowl(seed, "bowl", (0.07, 0.08), (0.05, 0.06))


def cereal_bowl(seed: int = 0) -> AssetSpec:
    """A wide bowl of cereal to scoop from (Scoop Cereal's source, tasks.md, 4.7), 17-18 cm across
    and 5-5.5 cm deep, 0.8 kg (a ceramic mixing bowl: the 0.3 kg of ``bowl`` slid 2.3 cm under the
    spoon's drag through the pile), the ``bowl``'s shape: a category of its own so that a task can hold it
    beside a ``bowl`` (and the pipeline capture both). The cereal is the task's fill."""
    return _bowl(seed, "cereal_bowl", (0.085, 0.09), (0.05, 0.055), mass=0.8)


def _bowl(seed: int, category: str, r_range, h_range, mass: float = 0.3) -> AssetSpec:
    """A flared bowl named ``category``, its rim's radius and its height drawn from the ranges."""
    rng = np.random.default_rng(seed)
    r, h = rng.uniform(*r_range), rng.uniform(*h_range)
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
    kp = {"inside": {"link": category, "position": [0.0, 0.0, float(h * 0.6)], "orientation": DOWN_QUAT},
          "rim": {"link": category, "position": [float(r), 0.0, float(h)]}}
    return AssetSpec(f"{category}_{seed}", category, [link(category, parts, mass, (0.85, 0.88, 0.9, 1))], keypoints=kp,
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
    return AssetSpec(f"plate_{seed}", "plate", [link("plate", parts, 0.4, (0.95, 0.95, 0.95, 1))], keypoints=kp,
                     provenance={"kind": "procedural", "seed": seed})


def milk_carton(seed: int = 0) -> AssetSpec:
    rng = np.random.default_rng(seed)
    a, h = rng.uniform(0.065, 0.075), rng.uniform(0.19, 0.21)
    body = box([0, 0, h * 0.4], [a, a, h * 0.8])
    roof = trimesh.convex.convex_hull(np.array([[x, y, h * 0.8] for x in (-a / 2, a / 2) for y in (-a / 2, a / 2)]
                                               + [[x, 0.0, h] for x in (-a / 2, a / 2)]))
    parts = [body, roof]
    kp = {"grasp": {"link": "milk_carton", "position": [0.0, 0.0, float(h * 0.5)], "orientation": [0.5, 0.5, 0.5, 0.5]},
          "spout": {"link": "milk_carton", "position": [float(a / 2), 0.0, float(h * 0.9)]}}
    return AssetSpec(f"milk_carton_{seed}", "milk_carton", [link("milk_carton", parts, 1.0, (0.95, 0.95, 0.98, 1))],
                     keypoints=kp, provenance={"kind": "procedural", "seed": seed})


def onigiri(seed: int = 0) -> AssetSpec:
    rng = np.random.default_rng(seed)
    s, t = rng.uniform(0.075, 0.085), rng.uniform(0.03, 0.035)
    pts = [[y * 0.0 + x, y, z] for x in (-t / 2, t / 2)
           for y, z in ((-s / 2, 0.0), (s / 2, 0.0), (0.0, s * 0.87))]
    tri = trimesh.convex.convex_hull(np.array(pts))
    # approach against its face (+x, across the thickness), the fingers closing level across its
    # width at 45 % of its height (3.6-4.1 cm against the Piper's 70 mm); closing vertically
    # across its 6.5-7.4 cm height the lower finger met the floor it stands on (tasks.md, 4.6)
    kp = {"grasp": {"link": "onigiri", "position": [0.0, 0.0, float(s * 0.45)], "orientation": FRONT_QUAT_Y}}
    return AssetSpec(f"onigiri_{seed}", "onigiri", [link("onigiri", [tri], 0.11, (0.97, 0.97, 0.95, 1))],
                     keypoints=kp, provenance={"kind": "procedural", "seed": seed})


# ---------------------------------------------------------------------------------- kitchen set


SPOON_GRASP_HEIGHT = 0.027
"""m: the spoon's ``grasp`` (on its raised grip, at the centre of mass) over the table. As for the
basting brush (``BRUSH_GRASP_HEIGHT``): the Gen3's 2F-85 pads are 38 mm long and centred on the
TCP, so a top-down grasp of a handle lying flat stops with the TCP 19 mm up, the pads on the
table (tasks.md, 4.7); this spoon's neck rises behind its bowl to a level grip, like a serving
spoon's, so that the TCP at the grasp leaves the pads 8 mm clear of the table."""
SPOON_GRIP_THICKNESS = 0.007
"""m: the grip's thickness (what the pads pinch; a 2.5 mm steel strip gave them a contact patch
too short to hold the spoon's turn about the closing axis while it scoops)."""


def spoon(seed: int = 0) -> AssetSpec:
    """A serving spoon resting face up along x on its bowl (+x) and a foot at the end of its grip
    (-x): a shallow elliptical bowl, a neck rising from its back rim to a level grip
    ``SPOON_GRASP_HEIGHT`` up (the Gen3's pads clear the table at the grasp), the ``grasp`` on the
    grip over the centre of mass, top-down, the fingers closing across; ``scoop`` at the bowl's
    middle; ``extra["spoon_bowl"]`` gives the bowl's centre, half-axes and depth (what holds a
    scoop)."""
    rng = np.random.default_rng(seed)
    L = rng.uniform(0.17, 0.19)
    a, b = rng.uniform(0.026, 0.03), rng.uniform(0.018, 0.021)  # bowl half-length (x), half-width (y)
    d, w, n = 0.009, 0.0015, 12  # bowl depth, steel thickness, wall segments
    xb = L / 2 - a

    def ring(s, z, ang):
        return [xb + s * a * math.cos(ang), s * b * math.sin(ang), z]

    angs = np.linspace(0, 2 * math.pi, 25)[:-1]
    parts = [hull([ring(0.5, z, g) for g in angs for z in (0.0, w)])]  # the flat bottom
    ds = 0.002 / b  # wall thickness, as a fraction of the radii
    for i in range(n):
        a0, a1 = 2 * math.pi * i / n, 2 * math.pi * (i + 1) / n
        parts.append(hull([ring(s, z, g) for g in (a0, a1)
                            for s, z in ((0.5 - ds, w), (0.5, 0.0), (1.0 - ds, d), (1.0, d - w))]))
    th, tg = 0.0025, SPOON_GRIP_THICKNESS  # the neck's steel, the grip
    zg = SPOON_GRASP_HEIGHT - tg / 2  # the grip's underside
    x0, xr, x1 = xb - a + 0.004, xb - a - 0.028, -L / 2  # the neck's start (on the rim), the riser's end, the end
    neck = slab_x([(x0, 0.008, d - th, th), (xr, 0.012, zg + tg - th, th)])
    grip = slab_x([(xr, 0.012, zg, tg), (x1 + 0.01, 0.02, zg, tg), (x1, 0.016, zg, tg)])
    foot = box([x1 + 0.008, 0.0, (zg + 0.002) / 2], [0.01, 0.012, zg + 0.002])
    parts += [neck, grip, foot]
    com_x = float(mass_props(parts, 0.045)[0][0])
    xg = min(com_x, xr - 0.015)  # on the level grip, clear of the riser
    kp = {"grasp": {"link": "spoon", "position": [xg, 0.0, SPOON_GRASP_HEIGHT], "orientation": DOWN_QUAT},
          "scoop": {"link": "spoon", "position": [float(xb), 0.0, float(w + 0.003)]}}
    return AssetSpec(f"spoon_{seed}", "spoon", [link("spoon", parts, 0.045, (0.8, 0.8, 0.83, 1))], keypoints=kp,
                     friction=(0.5, 0.4), provenance={"kind": "procedural", "seed": seed},
                     extra={"spoon_bowl": {"center": [float(xb), 0.0, 0.0], "half_axes": [float(a), float(b)],
                                           "depth": float(d)}})


BRUSH_GRASP_HEIGHT = 0.027
"""m: the basting brush's ``grasp`` (on its raised handle, next to the centre of mass) over the
table. The Gen3's 2F-85 pads are 38 mm long and centred on the TCP, so a top-down grasp of a
handle lying flat stops with the TCP 19 mm up, the pads pinching an 8 mm handle by their lower
edge only (tasks.md, 4.5); this handle rises behind the ferrule and runs level to a foot at its
end instead, so that the TCP at the grasp leaves the pads 8 mm clear of the table. The grasp
lies within 1.5 cm of the centre of mass: held 9 cm behind it (the handle's far end), the
brush turned about the fingers' closing axis as it was carried and its bristles sagged 3-6 mm
(measured, seeds 0 and 3)."""


BRUSH_HEAD_DEPTH = 0.0085  # m: the bristle head's thickness at its middle (11 mm at the ferrule, 6 at the tip)


def basting_brush(seed: int = 0) -> AssetSpec:
    """A silicone basting brush resting on its bristle head (+x) and a foot at the end of its
    handle (-x): behind the ferrule the flat handle rises ("offset", like an offset spatula's) and
    runs level at ``BRUSH_GRASP_HEIGHT`` to the foot; its grasp lies on the level part next to the
    riser. The bristles' flat bottom face (the one that strokes) lies on the table;
    ``extra["bristle_face"]`` gives its four corners; the ``bristles`` keypoint lies on the head's
    top over the face's middle, ``BRUSH_HEAD_DEPTH`` over the face (where a camera sees it)."""
    rng = np.random.default_rng(seed)
    L = rng.uniform(0.2, 0.23)
    hw, ht = rng.uniform(0.014, 0.017), 0.008  # handle width and thickness
    head_w, bl, fl = rng.uniform(0.035, 0.042), rng.uniform(0.035, 0.045), 0.02  # head width, bristle, ferrule
    xb0 = L / 2 - bl  # where the bristles start
    xf0 = xb0 - fl  # where the ferrule starts
    x_end, x_riser = -L / 2, xf0 - 0.016  # the handle's end, where its riser ends
    xg, zh = x_riser - 0.015, BRUSH_GRASP_HEIGHT - ht / 2  # the grasp; the level handle's underside

    def chamfered(x, wid, z, h, c=0.002):
        return [[x, sy * yz[0], z + yz[1]] for sy in (-1, 1)
                for yz in ((wid / 2 - c, 0.0), (wid / 2, c), (wid / 2, h - c), (wid / 2 - c, h))]

    riser = hull(chamfered(xf0 + 0.004, 0.75 * hw, 0.003, ht) + chamfered(x_riser, hw, zh, ht))
    handle = hull(chamfered(x_riser, hw, zh, ht) + chamfered(x_end, hw, zh, ht))
    foot = box([x_end + 0.006, 0, (zh + 0.002) / 2], [0.012, 0.8 * hw, zh + 0.002])
    ferrule = box([(xf0 + xb0) / 2, 0, 0.0075], [fl, 0.9 * head_w, 0.011])  # 2 mm over the table
    bristles = hull([[x, sy * wid / 2, z]
                      for x, wid, zs in ((xb0, 0.88 * head_w, (0.0, 0.011)), (L / 2, head_w, (0.0, 0.006)))
                      for sy in (-1, 1) for z in zs])
    wood, steel, red = (0.6, 0.42, 0.26, 1), (0.75, 0.75, 0.77, 1), (0.85, 0.2, 0.15, 1)
    parts = [riser, handle, foot, ferrule, bristles]
    vis = [colored(riser, wood), colored(handle, wood), colored(foot, wood), colored(ferrule, steel),
           colored(bristles, red)]
    face = [[xb0, -0.44 * head_w, 0.0], [L / 2, -head_w / 2, 0.0], [L / 2, head_w / 2, 0.0], [xb0, 0.44 * head_w, 0.0]]
    kp = {"grasp": {"link": "basting_brush", "position": [float(xg), 0.0, BRUSH_GRASP_HEIGHT],
                    "orientation": DOWN_QUAT},
          "bristles": {"link": "basting_brush", "position": [float((xb0 + L / 2) / 2), 0.0, BRUSH_HEAD_DEPTH]}}
    return AssetSpec(f"basting_brush_{seed}", "basting_brush", [link("basting_brush", parts, 0.05, visual_parts=vis)],
                     keypoints=kp, friction=(0.8, 0.6), provenance={"kind": "procedural", "seed": seed},
                     extra={"bristle_face": [[float(v) for v in c] for c in face], "handle_width": float(hw)})


def skewers(seed: int = 0) -> AssetSpec:
    """Two or three parallel skewers along x with four food pieces each, as one rigid body: the
    pieces rest on the table (or across a grill's bars), the free stick ends point at the robot (-x)."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 4))
    L, s = rng.uniform(0.24, 0.27), rng.uniform(0.022, 0.026)  # stick length, food piece height and width
    lengths = s * rng.uniform(0.7, 1.0, size=4)  # piece lengths along the stick
    pitch, stick, gap = s + 0.012, 0.004, 0.004
    ys = (np.arange(n) - (n - 1) / 2) * pitch
    x_food0 = -L / 2 + 0.09  # the stick's free end (the grasp) is 9 cm long
    sticks, food = [], []
    for y in ys:
        sticks.append(box([0, y, s / 2], [L, stick, stick]))
        x = x_food0
        for li in lengths:
            food.append(box([x + li / 2, y, s / 2], [li, s, s]))
            x += li + gap
    x_food1 = x - gap
    colors = [(0.55, 0.27, 0.15, 1), (0.3, 0.6, 0.2, 1), (0.55, 0.27, 0.15, 1), (0.9, 0.85, 0.7, 1)]
    vis = [colored(p, (0.85, 0.75, 0.55, 1)) for p in sticks]
    vis += [colored(p, colors[i % 4]) for i, p in enumerate(food)]
    mass = 950.0 * sum(p.volume for p in food) + 0.002 * n  # food ~ water; a bamboo stick ~ 2 g
    kp = {"grasp": {"link": "skewers", "position": [float(-L / 2 + 0.025), float(ys[0]), float(s / 2)],
                    "orientation": DOWN_QUAT},
          "food": {"link": "skewers", "position": [float((x_food0 + x_food1) / 2), 0.0, float(s / 2)]}}
    return AssetSpec(f"skewers_{seed}", "skewers", [link("skewers", sticks + food, float(mass), visual_parts=vis)],
                     keypoints=kp, friction=(0.9, 0.7), provenance={"kind": "procedural", "seed": seed})


def _pan_dims(seed: int):
    """The frying pan's rim radius, wall height and wall thickness: shared by :func:`pan` and
    :func:`pan_lid`, so that ``pan_lid(seed)`` fits ``pan(seed)``."""
    rng = np.random.default_rng(seed)
    return rng, rng.uniform(0.115, 0.13), rng.uniform(0.04, 0.05), 0.004


def _lid_lip(r, wall):
    """The lid's locating lip: outer radius 4 mm inside the pan wall's inner faces (16 flat
    segments, leaning out by ``PAN_FLARE``) at the lip's foot, 8 mm under the rim."""
    lip_h = 0.008
    return (r - wall - lip_h * math.tan(PAN_FLARE)) * math.cos(math.pi / 16) - 0.004, lip_h


PAN_FLARE = math.radians(25)
"""rad the pan's wall leans out from the vertical (a frying pan's flared sides): tipped about 70
degrees the far wall already slopes down and out, and the food rolls off it (a vertical wall
held the pieces until the pan was tipped past 90 degrees, which the loosely held pan did not
reach: docs/tasks.md, Pour Food)."""


def flared_ring(r0: float, r1: float, wall: float, z0: float, z1: float, segments: int) -> list[trimesh.Trimesh]:
    """A wall of ``segments`` convex pieces leaning out from radius ``r0`` (outer) at ``z0`` to
    ``r1`` at ``z1``, ``wall`` thick."""
    parts = []
    for i in range(segments):
        a0, a1 = 2 * math.pi * i / segments, 2 * math.pi * (i + 1) / segments
        pts = [[rr * math.cos(a), rr * math.sin(a), z] for a in (a0, a1)
               for rr, z in ((r0 - wall, z0), (r0, z0), (r1 - wall, z1), (r1, z1))]
        parts.append(trimesh.convex.convex_hull(np.array(pts)))
    return parts


PAN_MASS = 1.0  # kg (tasks.md, 4.4; 0.6 kg turned in the fingers as much)
PAN_GRASP_OUT = 0.010
"""m: the pan's ``handle`` keypoint lies this far out from the rim (level), so that the 2F-85's
pads (11 mm either side of the TCP along the handle) end 1-2 mm short of the wall."""


def pan(seed: int = 0) -> AssetSpec:
    """A frying pan: a disc bottom, a ring of wall segments and a long handle rising toward -x. Its
    ``handle`` is grasped top-down at the handle's root (``PAN_GRASP_OUT`` out from the rim), the
    fingers closing across the 20 mm neck."""
    rng, r, h, wall = _pan_dims(seed)
    hl = rng.uniform(0.17, 0.2)  # handle length from the rim
    tb = 0.005
    rb = r - h * math.tan(PAN_FLARE)  # the bottom's radius: the wall flares out to the rim
    bottom = trimesh.creation.cylinder(radius=rb, height=tb, sections=32)
    bottom.apply_translation([0, 0, tb / 2])
    body = [bottom] + flared_ring(rb, r, wall, tb, h, 16)
    rise, z0 = math.radians(12), 0.75 * h  # the handle's axis: from the wall at z0, rising 12 degrees

    def station(sd, wid, th):
        x, z = -r - sd * math.cos(rise), z0 + sd * math.sin(rise)
        return (x, wid, z - th / 2, th)

    handle = [slab_x([station(-0.003 - 0.25 * h * math.tan(PAN_FLARE), 0.02, 0.012), station(0.05, 0.02, 0.012)]),
              slab_x([station(0.05, 0.024, 0.014), station(hl, 0.03, 0.014)])]
    # the grasp at the handle's root, the fingers' pads (22 mm wide) 1-2 mm short of the rim: held
    # 60 % along the handle (0.225 m from the pan's middle) the pan turned in the fingers, which
    # squeeze a handle with about 17 N (14 degrees at a 9 cm lift, at 0.2 kg as at 1 kg), and a
    # pour dropped it; held at the root it turns 25-30 degrees and stays held (docs/tasks.md)
    g = station(PAN_GRASP_OUT / math.cos(rise), 0.0, 0.0)
    vis = [colored(p, (0.2, 0.2, 0.22, 1)) for p in body] + [colored(p, (0.1, 0.08, 0.07, 1)) for p in handle]
    kp = {"handle": {"link": "pan", "position": [float(g[0]), 0.0, float(g[2])], "orientation": DOWN_QUAT},
          "inside": {"link": "pan", "position": [0.0, 0.0, float(tb + 0.02)], "orientation": DOWN_QUAT},
          "rim": {"link": "pan", "position": [float(r), 0.0, float(h)]}}
    return AssetSpec(f"pan_{seed}", "pan", [link("pan", body + handle, PAN_MASS, visual_parts=vis)], keypoints=kp,
                     friction=(0.7, 0.5), provenance={"kind": "procedural", "seed": seed})


def pan_lid(seed: int = 0) -> AssetSpec:
    """The lid of ``pan(seed)``: a thin disc overhanging the rim, a lip underneath that keeps it
    centred in the pan, and a knob. On the pan its frame sits ``lip height`` below the rim."""
    _, r, _, wall = _pan_dims(seed)
    r_lip, lip_h = _lid_lip(r, wall)
    t = 0.004
    disc = trimesh.creation.cylinder(radius=r + 0.004, height=t, sections=32)
    disc.apply_translation([0, 0, lip_h + t / 2])
    stem = trimesh.creation.cylinder(radius=0.008, height=0.016, sections=12)
    stem.apply_translation([0, 0, lip_h + t + 0.008])
    cap = trimesh.creation.cylinder(radius=0.018, height=0.012, sections=16)
    cap.apply_translation([0, 0, lip_h + t + 0.016 + 0.006])
    lip = ring(r_lip, 0.003, lip_h, 0.0, 16)
    parts = [disc, stem, cap] + lip
    vis = ([colored(disc, (0.6, 0.65, 0.7, 0.6))] + [colored(p, (0.1, 0.08, 0.07, 1)) for p in (stem, cap)]
           + [colored(p, (0.7, 0.7, 0.72, 1)) for p in lip])
    kp = {"knob": {"link": "pan_lid", "position": [0.0, 0.0, float(lip_h + t + 0.022)], "orientation": DOWN_QUAT}}
    return AssetSpec(f"pan_lid_{seed}", "pan_lid", [link("pan_lid", parts, 0.45, visual_parts=vis)], keypoints=kp,
                     friction=(0.6, 0.5), provenance={"kind": "procedural", "seed": seed},
                     extra={"lip_height": float(lip_h)})


def cereal_container(seed: int = 0) -> AssetSpec:
    """A tall open-top plastic cereal container: a bottom and four walls, narrow along y so a
    gripper can close across it."""
    rng = np.random.default_rng(seed)
    D, W, H = rng.uniform(0.11, 0.13), rng.uniform(0.065, 0.075), rng.uniform(0.23, 0.27)
    w, tb = 0.003, 0.004
    parts = [
        box([0, 0, tb / 2], [D, W, tb]),  # bottom
        box([-D / 2 + w / 2, 0, H / 2], [w, W, H]),  # front and back
        box([D / 2 - w / 2, 0, H / 2], [w, W, H]),
        box([0, -W / 2 + w / 2, H / 2], [D - 2 * w, w, H]),  # sides
        box([0, W / 2 - w / 2, H / 2], [D - 2 * w, w, H]),
    ]
    kp = {"grasp": {"link": "cereal_container", "position": [float(-D / 2 + 0.02), 0.0, float(H * 0.55)],
                    "orientation": FRONT_QUAT_Y},
          "opening": {"link": "cereal_container", "position": [0.0, 0.0, float(H)], "orientation": DOWN_QUAT}}
    return AssetSpec(f"cereal_container_{seed}", "cereal_container",
                     [link("cereal_container", parts, 0.25, (0.85, 0.9, 0.95, 0.7))], keypoints=kp,
                     friction=(0.5, 0.4), provenance={"kind": "procedural", "seed": seed},
                     extra={"size": [float(D), float(W), float(H)]})


def _granule(category: str, seed: int, radius_range, mass: float, count: int, rgba, friction) -> AssetSpec:
    """One piece of a granular fill: a slightly irregular 80-face sphere resting on a face."""
    rng = np.random.default_rng(seed)
    piece = trimesh.creation.icosphere(1, rng.uniform(*radius_range))
    piece.apply_scale(rng.uniform(0.95, 1.05, size=3))
    piece = piece.convex_hull
    down = piece.face_normals[np.argmin(piece.face_normals[:, 2])]
    piece.apply_transform(trimesh.geometry.align_vectors(down, [0.0, 0.0, -1.0]))
    piece.apply_translation(-piece.vertices.mean(0))
    r = float(np.linalg.norm(piece.vertices, axis=1).max())  # bounding radius
    lift = -piece.bounds[0, 2]
    piece.apply_translation([0, 0, lift])
    kp = {"center": {"link": category, "position": [0.0, 0.0, float(lift)]}}
    return AssetSpec(f"{category}_{seed}", category, [link(category, [piece], mass, rgba)], keypoints=kp,
                     friction=friction, provenance={"kind": "procedural", "seed": seed},
                     extra={"granular": {"count": count, "radius": r}})


def cereal(seed: int = 0) -> AssetSpec:
    """A puffed cereal piece, 8-10 mm across, 0.1 g; pour ``extra["granular"]["count"]`` of them."""
    return _granule("cereal", seed, (0.0042, 0.0047), 1e-4, 60, (0.9, 0.7, 0.3, 1), (0.6, 0.5))


def food(seed: int = 0) -> AssetSpec:
    """A diced food piece, 12-15 mm across, 1.2 g; pour ``extra["granular"]["count"]`` of them."""
    return _granule("food", seed, (0.0063, 0.0071), 1.2e-3, 25, (0.85, 0.35, 0.2, 1), (0.8, 0.6))


def granular_positions(n: int, center, radius_xy: float, z0: float, r: float, seed: int = 0) -> np.ndarray:
    """``n`` non-overlapping centres [n, 3] for spheres of radius ``r`` filling a container: a
    square lattice (cell 2.25 r), layer above layer from the floor at height ``z0`` up, each
    layer in the disc of radius ``radius_xy`` about ``center`` (x, y) so that every sphere lies
    wholly inside it, nearest the axis first; alternate layers shifted by half a cell, every
    centre jittered by up to 0.1 r along each axis (so no two are closer than 2.05 r)."""
    if n < 0 or r <= 0:
        raise ValueError(f"granular_positions: n must be >= 0 and r > 0, got n={n}, r={r}")
    rng = np.random.default_rng(seed)
    jit, cell = 0.1 * r, 2.25 * r
    reach = radius_xy - r - jit * math.sqrt(2)  # lattice points this close to the axis keep the sphere inside
    if reach < 0:
        raise ValueError(f"granular_positions: a sphere of radius {r} does not fit in radius_xy={radius_xy}")
    k = int(reach // cell) + 2
    grid = np.stack(np.meshgrid(np.arange(-k, k + 1), np.arange(-k, k + 1), indexing="ij"), -1).reshape(-1, 2) * cell
    layers = []
    for shift in (0.0, cell / 2):
        pts = grid + shift
        pts = pts[np.linalg.norm(pts, axis=1) <= reach]
        layers.append(pts[np.lexsort((np.arctan2(pts[:, 1], pts[:, 0]), np.linalg.norm(pts, axis=1)))])
    out, layer = [], 0
    while len(out) < n:
        pts = layers[layer % 2]
        z = z0 + r + jit + layer * cell
        out.extend([x, y, z] for x, y in pts[: n - len(out)])
        layer += 1
    pos = np.asarray(out, dtype=float).reshape(-1, 3) + rng.uniform(-jit, jit, size=(n, 3))
    pos[:, :2] += np.asarray(center, dtype=float)[:2]
    return pos


LIBRARY: dict[str, Callable[[int], AssetSpec]] = {
    "banana": banana, "bread": bread, "cup": cup, "bowl": bowl, "cereal_bowl": cereal_bowl, "plate": plate, "milk_carton": milk_carton,
    "onigiri": onigiri, "drawer_cabinet": drawer_cabinet,
    "oven": oven, "microwave": microwave, "spoon": spoon, "basting_brush": basting_brush, "grill": grill,
    "skewers": skewers, "pan": pan, "pan_lid": pan_lid, "cereal_container": cereal_container,
    "cereal": cereal, "food": food,
}


def make_object(category: str, seed: int = 0) -> AssetSpec:
    if category not in LIBRARY:
        raise KeyError(f"unknown object category {category!r}; valid: {sorted(LIBRARY)}")
    return LIBRARY[category](seed)


def spec_digest(spec: AssetSpec) -> str:
    """A digest of everything a package is written from (geometry, masses, keypoints, joints,
    friction, extras): a cached library package whose digest differs was written by older code."""
    import hashlib
    import json

    h = hashlib.sha256()
    meta = {k: getattr(spec, k) for k in ("name", "category", "keypoints", "joints", "friction", "density", "extra")}
    meta["provenance"] = {k: v for k, v in spec.provenance.items() if k != "digest"}
    h.update(json.dumps(meta, sort_keys=True, default=str).encode())
    for lk in spec.links:
        h.update(json.dumps([lk.name, lk.mass, list(lk.com), list(lk.inertia)], default=float).encode())
        for mesh in (*lk.parts, *lk.visual_meshes):
            h.update(np.round(np.asarray(mesh.vertices, np.float64), 7).tobytes())
            h.update(np.asarray(mesh.faces, np.int64).tobytes())
    return h.hexdigest()[:16]


def library_spec(category: str, seed: int = 0) -> AssetSpec:
    """``make_object`` with its digest in the provenance (``provenance["digest"]``)."""
    spec = make_object(category, seed)
    spec.provenance = {**spec.provenance, "digest": spec_digest(spec)}
    return spec


def write_library(out_dir: str | Path, seed: int = 0, categories=None, overwrite: bool = True) -> dict[str, Path]:
    out = Path(out_dir)
    return {c: write_package(library_spec(c, seed), out / f"{c}_{seed}", overwrite=overwrite)
            for c in (categories or LIBRARY)}

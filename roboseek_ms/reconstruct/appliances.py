"""The library's fixtures: the drawer cabinet, the oven and the microwave (articulated, facing the
robot at -x) and the grill. See :mod:`roboseek_ms.reconstruct.objects` for the library itself."""

from __future__ import annotations

import math

import numpy as np

from roboseek_ms.reconstruct.package import AssetSpec
from roboseek_ms.reconstruct.shapes import DOWN_QUAT, FRONT_QUAT, FRONT_QUAT_Y, box, colored, feet, handle_bar, link, open_box


def drawer_cabinet(seed: int = 0) -> AssetSpec:
    """A box carcass open at the front (-x, facing the robot) with a sliding drawer and handle."""
    rng = np.random.default_rng(seed)
    D, W, H = rng.uniform(0.32, 0.36), rng.uniform(0.38, 0.42), rng.uniform(0.18, 0.22)
    t = 0.012  # board thickness
    gap = 0.004
    carcass = [
        box([0, 0, t / 2], [D, W, t]),  # bottom
        box([0, 0, H - t / 2], [D, W, t]),  # top
        box([0, -W / 2 + t / 2, H / 2], [D, t, H]),  # sides
        box([0, W / 2 - t / 2, H / 2], [D, t, H]),
        box([D / 2 - t / 2, 0, H / 2], [t, W, H]),  # back
    ]
    dd, dw, dh = D - 2 * t - gap, W - 2 * t - 2 * gap, H - 2 * t - 2 * gap
    # drawer frame: origin at the drawer's front face centre when closed
    x0 = -D / 2
    drawer = [
        box([dd / 2, 0, -dh / 2 + t / 2], [dd, dw, t]),  # tray bottom
        box([t / 2, 0, 0], [t, W - 2 * gap, H - 2 * gap]),  # front panel (covers the opening)
        box([dd - t / 2, 0, -dh / 2 + dh * 0.35], [t, dw, dh * 0.7]),  # back
        box([dd / 2, -dw / 2 + t / 2, -dh / 2 + dh * 0.35], [dd, t, dh * 0.7]),  # sides
        box([dd / 2, dw / 2 - t / 2, -dh / 2 + dh * 0.35], [dd, t, dh * 0.7]),
    ]
    handle_len, handle_off = 0.12, 0.03
    handle = [
        box([-handle_off, 0, 0], [0.012, handle_len, 0.012]),  # the bar
        box([-handle_off / 2, -handle_len / 2 + 0.006, 0], [handle_off, 0.012, 0.012]),  # posts
        box([-handle_off / 2, handle_len / 2 - 0.006, 0], [handle_off, 0.012, 0.012]),
    ]
    wood, dark = (0.62, 0.45, 0.3, 1), (0.2, 0.2, 0.22, 1)
    drawer_vis = [colored(p, wood) for p in drawer] + [colored(p, dark) for p in handle]
    travel = dd * 0.8
    links = [link("carcass", carcass, 6.0, wood), link("drawer", drawer + handle, 1.2, visual_parts=drawer_vis)]
    joints = [{"name": "drawer_joint", "type": "prismatic", "parent": "carcass", "child": "drawer",
               "axis": [-1.0, 0.0, 0.0], "origin": {"xyz": [x0, 0.0, H / 2], "rpy": [0.0, 0.0, 0.0]},
               "limits": [0.0, float(travel)], "damping": 20.0, "friction": 0.05}]  # a damped slide
    # grasp the bar from the front: approach along +x (TCP z), fingers closing along z
    kp = {
        "handle": {"link": "drawer", "position": [-handle_off, 0.0, 0.0], "orientation": [0.5, 0.5, 0.5, 0.5]},
        "inside": {"link": "drawer", "position": [float(dd / 2), 0.0, float(-dh / 2 + t + 0.03)], "orientation": DOWN_QUAT},
    }
    return AssetSpec(f"drawer_cabinet_{seed}", "drawer_cabinet", links, keypoints=kp, joints=joints,
                     friction=(0.6, 0.5), provenance={"kind": "procedural", "seed": seed},
                     extra={"size": [float(D), float(W), float(H)]})


def oven(seed: int = 0) -> AssetSpec:
    """A countertop toaster oven: a box carcass on feet, open at the front (-x, facing the robot),
    its door hinged at the bottom front edge (axis along y) swinging down toward -x, with a
    handle bar near the door's top edge. The door is inset in the opening, its outer face flush
    with the front; its centre of mass behind the hinge keeps it shut until pulled."""
    rng = np.random.default_rng(seed)
    D, W, H = rng.uniform(0.33, 0.37), rng.uniform(0.43, 0.47), rng.uniform(0.26, 0.30)
    t, gap, foot, td = 0.01, 0.003, 0.03, 0.02  # board, door gap, feet height, door thickness
    carcass = open_box(D, W, H, foot, t) + feet(D, W, foot)
    hinge_z = foot + t + gap
    Wd, Hd = W - 2 * t - 2 * gap, H - foot - 2 * t - 2 * gap
    off, bar_z = 0.03, Hd - 0.035
    door = [box([td / 2, 0, Hd / 2], [td, Wd, Hd])]  # door frame: origin on the hinge line
    handle = handle_bar("y", 0.6 * Wd, off, (0.0, bar_z))
    steel, glass, dark = (0.75, 0.75, 0.77, 1), (0.1, 0.1, 0.12, 1), (0.15, 0.15, 0.16, 1)
    window = box([-0.0005, 0, Hd * 0.45], [0.001, Wd * 0.8, Hd * 0.55])
    door_vis = [colored(door[0], steel), colored(window, glass)] + [colored(p, dark) for p in handle]
    links = [link("carcass", carcass, 6.0, steel), link("door", door + handle, 0.9, visual_parts=door_vis)]
    joints = [{"name": "door_joint", "type": "revolute", "parent": "carcass", "child": "door",
               # about -y, a positive angle turns the door's top toward -x (down and out)
               "axis": [0.0, -1.0, 0.0], "origin": {"xyz": [-D / 2, 0.0, hinge_z], "rpy": [0.0, 0.0, 0.0]},
               "limits": [0.0, math.pi / 2], "damping": 0.3, "friction": 0.05}]
    kp = {
        "handle": {"link": "door", "position": [-off, 0.0, float(bar_z)], "orientation": FRONT_QUAT},
        "inside": {"link": "carcass", "position": [float((td - t) / 2), 0.0, float(foot + t + 0.03)],
                   "orientation": DOWN_QUAT},
    }
    return AssetSpec(f"oven_{seed}", "oven", links, keypoints=kp, joints=joints, friction=(0.6, 0.5),
                     provenance={"kind": "procedural", "seed": seed}, extra={"size": [float(D), float(W), float(H)]})


def microwave(seed: int = 0) -> AssetSpec:
    """A countertop microwave: a box carcass open at the front (-x), a control panel on the right
    (-y, seen from the robot) and the door over the cavity hinged at the left edge (+y, axis along
    z) swinging open toward -x, a vertical handle bar near its free edge."""
    rng = np.random.default_rng(seed)
    D, W, H = rng.uniform(0.33, 0.37), rng.uniform(0.43, 0.47), rng.uniform(0.25, 0.29)
    Wp = rng.uniform(0.09, 0.11)  # control panel width
    t, gap, foot, td = 0.01, 0.003, 0.01, 0.02
    zc = (foot + H) / 2
    y_div = -W / 2 + t + Wp  # the cavity runs from the divider to the left side
    carcass = open_box(D, W, H, foot, t) + [
        box([t / 2, y_div - t / 2, zc], [D - t, t, H - foot - 2 * t]),  # divider (cavity | electronics)
        box([-D / 2 + t / 2, (y_div - W / 2 + t) / 2, zc], [t, Wp, H - foot - 2 * t]),  # control panel
    ] + feet(D, W, foot)
    hinge_y, hinge_z = W / 2 - t - gap, foot + t + gap
    Wd, Hd = hinge_y - (y_div + gap), H - foot - 2 * t - 2 * gap
    off, bar_y = 0.03, -Wd + 0.035
    door = [box([td / 2, -Wd / 2, Hd / 2], [td, Wd, Hd])]  # door frame: origin on the hinge line
    handle = handle_bar("z", 0.6 * Hd, off, (bar_y, Hd / 2))
    white, glass, dark = (0.92, 0.92, 0.9, 1), (0.1, 0.1, 0.12, 1), (0.2, 0.2, 0.22, 1)
    window = box([-0.0005, -Wd * 0.45, Hd / 2], [0.001, Wd * 0.65, Hd * 0.7])
    door_vis = [colored(door[0], white), colored(window, glass)] + [colored(p, dark) for p in handle]
    links = [link("carcass", carcass, 11.0, white), link("door", door + handle, 1.5, visual_parts=door_vis)]
    joints = [{"name": "door_joint", "type": "revolute", "parent": "carcass", "child": "door",
               # about -z, a positive angle swings the free edge (-y) toward -x
               "axis": [0.0, 0.0, -1.0], "origin": {"xyz": [-D / 2, hinge_y, hinge_z], "rpy": [0.0, 0.0, 0.0]},
               "limits": [0.0, 1.75], "damping": 0.3, "friction": 0.05}]
    kp = {
        # the bar is vertical: approach along +x with the fingers closing across it (along y)
        "handle": {"link": "door", "position": [-off, float(bar_y), float(Hd / 2)], "orientation": FRONT_QUAT_Y},
        "inside": {"link": "carcass", "position": [float((td - t) / 2), float((y_div + W / 2 - t) / 2),
                                                   float(foot + t + 0.03)], "orientation": DOWN_QUAT},
    }
    return AssetSpec(f"microwave_{seed}", "microwave", links, keypoints=kp, joints=joints, friction=(0.6, 0.5),
                     provenance={"kind": "procedural", "seed": seed}, extra={"size": [float(D), float(W), float(H)]})


def grill(seed: int = 0) -> AssetSpec:
    """A low tabletop charcoal grill: a steel tray on short legs with a rack of bars along y across
    its top (the skewers lie across them along x). Heavy: it stays put."""
    rng = np.random.default_rng(seed)
    D, W, Hb = rng.uniform(0.24, 0.27), rng.uniform(0.38, 0.42), rng.uniform(0.08, 0.1)
    leg, t, bar = 0.02, 0.004, 0.005
    zw, zt = leg + Hb / 2, leg + Hb  # wall centre, wall top
    tray = [
        box([0, 0, leg + t / 2], [D, W, t]),  # bottom
        box([-D / 2 + t / 2, 0, zw], [t, W, Hb]),  # front and back walls
        box([D / 2 - t / 2, 0, zw], [t, W, Hb]),
        box([0, -W / 2 + t / 2, zw], [D - 2 * t, t, Hb]),  # side walls
        box([0, W / 2 - t / 2, zw], [D - 2 * t, t, Hb]),
    ]
    legs = feet(D, W, leg, inset=0.02, size=0.02)
    nb = int((D - 0.03) / 0.022) + 1
    rack = [box([0, sy * (W / 2 - 0.012), zt + bar / 2], [D - 0.01, bar, bar]) for sy in (-1, 1)]  # rails
    rack += [box([x, 0, zt + bar / 2], [bar, W - 0.024, bar]) for x in np.linspace(-D / 2 + 0.015, D / 2 - 0.015, nb)]
    black, steel = (0.12, 0.12, 0.13, 1), (0.7, 0.7, 0.72, 1)
    parts = tray + legs + rack
    vis = [colored(p, black) for p in tray + legs] + [colored(p, steel) for p in rack]
    kp = {"rack": {"link": "grill", "position": [0.0, 0.0, float(zt + bar)], "orientation": DOWN_QUAT}}
    return AssetSpec(f"grill_{seed}", "grill", [link("grill", parts, 3.0, visual_parts=vis)], keypoints=kp,
                     friction=(0.8, 0.6), provenance={"kind": "procedural", "seed": seed},
                     extra={"size": [float(D), float(W), float(zt + bar)]})

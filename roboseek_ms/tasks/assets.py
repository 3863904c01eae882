"""One builder for every asset package: a ManiSkill actor (one link) or articulation.

Visual mesh, convex parts as separate collision shapes (one ``add_convex_collision_from_file``
per part: SAPIEN would split a multi-part file by connected component or by node depending on
the format), mass and inertia from the package (not from the hulls), friction, and for
articulations joint limits, with damping and friction set after building (values given to the
builder are dropped). Works on ``physx_cpu`` and ``physx_cuda`` alike (scene builders).
"""

from __future__ import annotations

import math
import os

import numpy as np
import sapien

from roboseek_ms.reconstruct.package import read_package
from roboseek_ms.utils.geometry import euler_to_quat


def _rot_x_to(axis) -> np.ndarray:
    """Quaternion (wxyz) turning +x onto ``axis`` (SAPIEN joints move along their frame's x)."""
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    x = np.array([1.0, 0.0, 0.0])
    c = float(np.dot(x, a))
    if c > 1 - 1e-9:
        return np.array([1.0, 0.0, 0.0, 0.0])
    if c < -1 + 1e-9:
        return np.array([0.0, 0.0, 0.0, 1.0])
    v = np.cross(x, a)
    v = v / np.linalg.norm(v)
    ang = math.acos(c)
    return np.array([math.cos(ang / 2), *(v * math.sin(ang / 2))])


def _pose(xyz, rpy=(0.0, 0.0, 0.0)) -> sapien.Pose:

    return sapien.Pose(list(map(float, xyz)), list(euler_to_quat(*rpy)))


def _add_link_shapes(builder, pkg: dict, link: dict, material) -> None:
    root = pkg["root"]
    builder.add_visual_from_file(os.path.join(root, link["visual"]))
    for rel in link["collision_parts"]:
        builder.add_convex_collision_from_file(os.path.join(root, rel), material=material)
    inertia = np.maximum(np.asarray(link.get("inertia", [1e-5] * 3), dtype=float), 1e-9)
    builder.set_mass_and_inertia(float(link["mass"]), sapien.Pose(list(map(float, link.get("com", [0, 0, 0])))), inertia)


def build_asset(scene, package_dir, name: str | None = None, initial_pose: sapien.Pose | None = None,
                body_type: str = "dynamic", fix_root_link: bool = True):
    """Load the package at ``package_dir`` into a ManiSkill scene. Returns an ``Actor`` for a
    one-link asset, an ``Articulation`` (root fixed by default) otherwise."""
    pkg = read_package(package_dir)
    name = name or pkg["name"]
    fr = pkg.get("friction", {"static": 0.8, "dynamic": 0.6})
    material = sapien.pysapien.physx.PhysxMaterial(float(fr["static"]), float(fr["dynamic"]), 0.0)
    initial_pose = initial_pose or sapien.Pose()
    links = pkg["links"]
    if len(links) == 1 and not pkg.get("joints"):
        b = scene.create_actor_builder()
        _add_link_shapes(b, pkg, links[0], material)
        b.initial_pose = initial_pose
        if body_type == "static":
            return b.build_static(name=name)
        if body_type == "kinematic":
            return b.build_kinematic(name=name)
        return b.build(name=name)

    ab = scene.create_articulation_builder()
    ab.initial_pose = initial_pose
    joints_by_child = {j["child"]: j for j in pkg["joints"]}
    builders = {}
    order = [links[0]["name"]]
    while len(order) < len(links):  # parents before children
        grew = False
        for j in pkg["joints"]:
            if j["parent"] in order and j["child"] not in order:
                order.append(j["child"])
                grew = True
        if not grew:
            raise ValueError(f"{pkg['root']}/asset.json: links not connected by joints: "
                             f"{sorted({lk['name'] for lk in links} - set(order))}")
    by_name = {lk["name"]: lk for lk in links}
    for lname in order:
        j = joints_by_child.get(lname)
        lb = ab.create_link_builder(builders[j["parent"]] if j else None)
        lb.set_name(lname)
        _add_link_shapes(lb, pkg, by_name[lname], material)
        if j is None:
            lb.set_joint_properties("fixed" if fix_root_link else "undefined", [], sapien.Pose(), sapien.Pose())
        else:
            q = _rot_x_to(j["axis"])
            origin = _pose(j["origin"]["xyz"], j["origin"].get("rpy", (0, 0, 0)))
            lb.set_joint_name(j["name"])
            lb.set_joint_properties(j["type"], [list(map(float, j["limits"]))], origin * sapien.Pose(q=q),
                                    sapien.Pose(q=q), friction=0.0, damping=0.0)
        builders[lname] = lb
    art = ab.build(name=name, fix_root_link=fix_root_link)
    for j in pkg["joints"]:
        joint = art.joints_map[j["name"]]
        joint.set_friction(float(j.get("friction", 0.0)))
        joint.set_drive_properties(0.0, float(j.get("damping", 0.0)))
    return art


def collision_shape_count(entity) -> int:
    """Collision shapes of an actor or articulation (sub-scene 0)."""
    if hasattr(entity, "links"):
        return sum(len(lk._objs[0].collision_shapes) for lk in entity.links)
    comp = entity._objs[0].find_component_by_type(sapien.pysapien.physx.PhysxRigidBaseComponent)
    return len(comp.collision_shapes)

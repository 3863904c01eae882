"""Writes the project's own URDFs for the Kinova Gen3 and the AgileX Piper.

Joint origins, axes, limits, masses and inertias come from :mod:`roboseek_ms.agents.facts`; the
geometry is the project's own: capsules between consecutive joint origins and actuator housings
along each joint axis, sized after the real arms. Collision shapes are URDF capsules and boxes
(primitives: fast and exact in PhysX); visuals are meshes generated here with trimesh, so that
renders look like the robots.

Files are generated on first use into a cache folder keyed by a hash of the generator and the
facts (``$ROBOSEEK_CACHE`` or ``~/.cache/roboseek_ms``), written to a temporary folder and renamed.
"""

from __future__ import annotations

import hashlib
import math
import os
import shutil
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from roboseek_ms.agents import facts as F
from roboseek_ms.utils.io import temp_dir

# ----------------------------------------------------------------------------------------------- #
# geometry description
# ----------------------------------------------------------------------------------------------- #


@dataclass(frozen=True)
class Capsule:
    a: tuple[float, float, float]
    b: tuple[float, float, float]
    radius: float
    color: str = "shell"
    collide: bool = True


@dataclass(frozen=True)
class Box:
    center: tuple[float, float, float]
    half: tuple[float, float, float]
    color: str = "shell"
    collide: bool = True


@dataclass(frozen=True)
class Cylinder:
    """Visual-only cylinder along an axis (actuator housings, rings)."""

    center: tuple[float, float, float]
    axis: tuple[float, float, float]
    radius: float
    length: float
    color: str = "ring"


@dataclass
class LinkGeom:
    parts: list = field(default_factory=list)


@dataclass(frozen=True)
class RobotSpec:
    name: str
    joints: tuple  # JointFact, tree order
    inertials: dict
    geometry: dict  # link -> LinkGeom
    colors: dict  # color name -> rgba
    extra_links: tuple = ()  # links with no inertial (frames)


def _axis_of(j: F.JointFact) -> np.ndarray:
    """Joint axis expressed in the parent link frame."""
    r, p, y = j.origin_rpy
    from scipy.spatial.transform import Rotation

    rot = Rotation.from_euler("xyz", [r, p, y]).as_matrix()  # extrinsic xyz == Rz Ry Rx
    return rot @ np.asarray(j.axis if j.axis is not None else (0, 0, 1.0))


def _chain_geometry(joints, radii: dict[str, float], housing: dict[str, float]) -> dict[str, LinkGeom]:
    """A capsule from each link's origin to each child joint's origin, a housing at each joint."""
    geom: dict[str, LinkGeom] = {}
    for j in joints:
        geom.setdefault(j.parent, LinkGeom())
        geom.setdefault(j.child, LinkGeom())
    for j in joints:
        r = radii.get(j.parent)
        if r is None:
            continue
        p = tuple(float(x) for x in j.origin_xyz)
        if np.linalg.norm(p) > 1e-4:
            geom[j.parent].parts.append(Capsule((0.0, 0.0, 0.0), p, r))
        if j.type != "fixed" and j.child in housing:
            hr = housing[j.child]
            # housing of the child's joint, drawn in the parent frame at the joint origin
            geom[j.parent].parts.append(Cylinder(p, tuple(_axis_of(j)), hr * 1.08, hr * 1.3))
    return geom


# ----------------------------------------------------------------------------------------------- #
# the two robots
# ----------------------------------------------------------------------------------------------- #

GEN3_FINGER_LOWER, GEN3_FINGER_UPPER = 0.0, F.ROBOTIQ_2F85_STROKE / 2  # per finger, 0 = closed


def gen3_spec() -> RobotSpec:
    pad_w, pad_t, pad_l = F.ROBOTIQ_2F85_PAD_SIZE
    zc = F.ROBOTIQ_2F85_PAD_CENTER_Z
    fingers = []
    for side, sign in (("left", -1.0), ("right", 1.0)):
        fingers.append(
            F.JointFact(f"{side}_finger_joint", "prismatic", "robotiq_arg2f_base_link", f"{side}_inner_finger",
                        (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, sign, 0.0),
                        GEN3_FINGER_LOWER, GEN3_FINGER_UPPER, 0.15, F.ROBOTIQ_2F85_GRIP_FORCE)
        )
    tcp = F.JointFact("tcp_joint", "fixed", "robotiq_arg2f_base_link", "tcp", (0.0, 0.0, zc), (0.0, 0.0, 0.0),
                      None, None, None, None, None)
    joints = tuple(F.GEN3_ARM_JOINTS) + (F.GEN3_GRIPPER_MOUNT, *fingers, tcp)
    radii = {
        "base_link": 0.048, "shoulder_link": 0.046, "half_arm_1_link": 0.045, "half_arm_2_link": 0.044,
        "forearm_link": 0.041, "spherical_wrist_1_link": 0.036, "spherical_wrist_2_link": 0.036,
        "bracelet_link": 0.036,
    }
    housing = {
        "shoulder_link": 0.048, "half_arm_1_link": 0.047, "half_arm_2_link": 0.046, "forearm_link": 0.044,
        "spherical_wrist_1_link": 0.038, "spherical_wrist_2_link": 0.037, "bracelet_link": 0.037,
    }
    geom = _chain_geometry(F.GEN3_ARM_JOINTS, radii, housing)
    # Kinova's standard base mount: a flat ring plate under the base
    geom["base_link"].parts.append(Box((0.0, 0.0, 0.006), (0.07, 0.07, 0.006), "ring"))
    g = geom.setdefault("robotiq_arg2f_base_link", LinkGeom())
    g.parts += [
        Capsule((0.0, 0.0, 0.012), (0.0, 0.0, 0.05), 0.038, "ring"),
        Box((0.0, 0.0, 0.07), (0.02, 0.056, 0.012), "ring"),
    ]
    for side, sign in (("left", -1.0), ("right", 1.0)):
        # pad inner face at y = 0 of the finger frame, body outwards (sign * y); moves with sign*q
        geom[f"{side}_inner_finger"] = LinkGeom([
            Box((0.0, sign * pad_t / 2, zc), (pad_w / 2, pad_t / 2, pad_l / 2), "pad"),
            Box((0.0, sign * (pad_t + 0.005), 0.095), (pad_w / 2, 0.005, 0.017), "shell"),
        ])
    inertials = dict(F.GEN3_INERTIALS)
    for side in ("left", "right"):
        inertials[f"{side}_inner_finger"] = _box_inertial(F.ROBOTIQ_2F85_FINGER_MASS, (0.0, 0.0, 0.11), (pad_w, 0.017, 0.07))
    return RobotSpec(
        name="kinova_gen3", joints=joints, inertials=inertials, geometry=geom,
        colors={"shell": (0.78, 0.79, 0.81, 1.0), "ring": (0.13, 0.13, 0.14, 1.0), "pad": (0.25, 0.25, 0.27, 1.0)},
        extra_links=("end_effector_link", "tcp"),
    )


def piper_spec() -> RobotSpec:
    tcp = F.JointFact("tcp_joint", "fixed", "gripper_base", "tcp", (0.0, 0.0, F.PIPER_FINGERTIP_Z), (0.0, 0.0, 0.0),
                      None, None, None, None, None)
    joints = tuple(F.PIPER_JOINTS) + (tcp,)
    arm = [j for j in F.PIPER_JOINTS if j.name in {f"joint{i}" for i in range(1, 7)}]
    radii = {"base_link": 0.05, "link2": 0.034, "link3": 0.03, "link5": 0.028}
    housing = {"link1": 0.05, "link2": 0.04, "link3": 0.036, "link4": 0.03, "link5": 0.03, "link6": 0.03}
    geom = _chain_geometry(arm, radii, housing)
    geom["link4"].parts.append(Capsule((0.0, 0.0, -0.03), (0.0, 0.0, 0.02), 0.03))
    geom["link6"].parts.append(Cylinder((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 0.032, 0.01))
    geom["gripper_base"] = LinkGeom([
        Capsule((0.0, 0.0, 0.005), (0.0, 0.0, 0.03), 0.032, "ring"),
        Box((0.0, 0.0, 0.047), (0.03, 0.066, 0.012)),
    ])
    (x0, y0, _), (x1, _, z1) = F.PIPER_FINGER_BBOX
    for finger in ("link7", "link8"):
        geom[finger] = LinkGeom([
            # thin plate at the tip (the contact face at z = 0 of the finger frame)
            Box((0.0, -0.02, 0.004), (0.011, 0.02, 0.004), "ring"),
            # the finger's root block up to the gripper base
            Box((0.0, (y0 - 0.04) / 2, z1 / 2), (x1, (-0.04 - y0) / 2, z1 / 2), "ring"),
        ])
    return RobotSpec(
        name="piper", joints=joints, inertials=dict(F.PIPER_INERTIALS), geometry=geom,
        colors={"shell": (0.93, 0.93, 0.94, 1.0), "ring": (0.1, 0.1, 0.11, 1.0), "pad": (0.1, 0.1, 0.11, 1.0)},
        extra_links=("tcp",),
    )


SPECS = {"kinova_gen3": gen3_spec, "piper": piper_spec}


def _box_inertial(mass, com, size) -> F.InertialFact:
    x, y, z = size
    return F.InertialFact(mass, com, (0.0, 0.0, 0.0),
                          (mass * (y * y + z * z) / 12, 0.0, 0.0, mass * (x * x + z * z) / 12, 0.0, mass * (x * x + y * y) / 12))


# ----------------------------------------------------------------------------------------------- #
# writing
# ----------------------------------------------------------------------------------------------- #


def _rpy_z_to(v: np.ndarray) -> tuple[float, float, float]:
    """rpy of a rotation that maps +z onto direction v."""
    from scipy.spatial.transform import Rotation

    v = v / np.linalg.norm(v)
    z = np.array([0.0, 0.0, 1.0])
    c = float(np.dot(z, v))
    if c > 1 - 1e-9:
        return (0.0, 0.0, 0.0)
    if c < -1 + 1e-9:
        return (math.pi, 0.0, 0.0)
    axis = np.cross(z, v)
    axis /= np.linalg.norm(axis)
    rot = Rotation.from_rotvec(axis * math.acos(c))
    with warnings.catch_warnings():  # gimbal lock still gives an equivalent rotation
        warnings.simplefilter("ignore", UserWarning)
        return tuple(float(x) for x in rot.as_euler("xyz"))


def _fmt(v) -> str:
    return " ".join(f"{float(x):.9g}" for x in v)


def _part_mesh(part):
    import trimesh
    from scipy.spatial.transform import Rotation

    if isinstance(part, Capsule):
        a, b = np.asarray(part.a), np.asarray(part.b)
        length = float(np.linalg.norm(b - a))
        m = trimesh.creation.capsule(height=length, radius=part.radius, count=[24, 24])
        # trimesh's capsule runs from z=0 to z=height in some versions and is centred in others
        m.apply_translation([0, 0, -m.bounds[:, 2].mean()])
        rot = Rotation.from_euler("xyz", _rpy_z_to(b - a)).as_matrix()
        t = np.eye(4)
        t[:3, :3], t[:3, 3] = rot, (a + b) / 2
        m.apply_transform(t)
        return m
    if isinstance(part, Box):
        m = trimesh.creation.box(extents=2 * np.asarray(part.half))
        m.apply_translation(part.center)
        return m
    if isinstance(part, Cylinder):
        m = trimesh.creation.cylinder(radius=part.radius, height=part.length, sections=40)
        rot = Rotation.from_euler("xyz", _rpy_z_to(np.asarray(part.axis))).as_matrix()
        t = np.eye(4)
        t[:3, :3], t[:3, 3] = rot, part.center
        m.apply_transform(t)
        return m
    raise TypeError(part)


def _collision_xml(part) -> str:
    if isinstance(part, Capsule) and part.collide:
        a, b = np.asarray(part.a), np.asarray(part.b)
        length = float(np.linalg.norm(b - a))
        return (f'    <collision><origin xyz="{_fmt((a + b) / 2)}" rpy="{_fmt(_rpy_z_to(b - a))}"/>'
                f'<geometry><capsule radius="{part.radius:.6g}" length="{length:.6g}"/></geometry></collision>\n')
    if isinstance(part, Box) and part.collide:
        return (f'    <collision><origin xyz="{_fmt(part.center)}" rpy="0 0 0"/>'
                f'<geometry><box size="{_fmt(2 * np.asarray(part.half))}"/></geometry></collision>\n')
    return ""


def urdf_text(spec: RobotSpec, mesh_dir: str = "meshes", collisions: bool = True) -> tuple[str, dict]:
    """Returns the URDF and ``{relative mesh path: trimesh}`` to write beside it.

    ``collisions=False`` leaves out the collision shapes: the kinematics-only variant that
    ManiSkill's IK controllers hand to pinocchio, whose URDF parser knows no capsules."""
    import trimesh

    meshes: dict[str, object] = {}
    links: list[str] = []
    for j in spec.joints:
        for name in (j.parent, j.child):
            if name not in links:
                links.append(name)
    out = [f'<?xml version="1.0"?>\n<!-- generated by roboseek_ms.agents.urdf_builder; numbers: see facts.py -->\n'
           f'<robot name={quoteattr(spec.name)}>\n']
    for cname, rgba in spec.colors.items():
        out.append(f'  <material name="{cname}"><color rgba="{_fmt(rgba)}"/></material>\n')
    for name in links:
        out.append(f"  <link name={quoteattr(name)}>\n")
        ine = spec.inertials.get(name)
        if ine is not None:
            ixx, ixy, ixz, iyy, iyz, izz = ine.inertia
            out.append(f'    <inertial><origin xyz="{_fmt(ine.com_xyz)}" rpy="{_fmt(ine.com_rpy)}"/><mass value="{ine.mass:.9g}"/>'
                       f'<inertia ixx="{ixx:.9g}" ixy="{ixy:.9g}" ixz="{ixz:.9g}" iyy="{iyy:.9g}" iyz="{iyz:.9g}" izz="{izz:.9g}"/></inertial>\n')
        geom = spec.geometry.get(name)
        if geom is not None and geom.parts:
            by_color: dict[str, list] = {}
            for part in geom.parts:
                by_color.setdefault(part.color, []).append(_part_mesh(part))
            for cname, parts in sorted(by_color.items()):
                rel = f"{mesh_dir}/{name}_{cname}.obj"
                meshes[rel] = trimesh.util.concatenate(parts)
                out.append(f'    <visual><origin xyz="0 0 0" rpy="0 0 0"/><geometry><mesh filename="{rel}"/></geometry>'
                           f'<material name="{cname}"/></visual>\n')
            if collisions:
                for part in geom.parts:
                    out.append(_collision_xml(part))
        out.append("  </link>\n")
    for j in spec.joints:
        jtype = j.type
        lower, upper = j.lower, j.upper
        if jtype == "continuous":  # finite bounds (SAPIEN would load continuous joints unbounded)
            jtype, lower, upper = "revolute", -F.GEN3_CONTINUOUS_BOUND, F.GEN3_CONTINUOUS_BOUND
        out.append(f'  <joint name={quoteattr(j.name)} type="{jtype}">\n'
                   f'    <parent link={quoteattr(j.parent)}/><child link={quoteattr(j.child)}/>\n'
                   f'    <origin xyz="{_fmt(j.origin_xyz)}" rpy="{_fmt(j.origin_rpy)}"/>\n')
        if jtype != "fixed":
            out.append(f'    <axis xyz="{_fmt(j.axis)}"/>\n'
                       f'    <limit lower="{lower:.9g}" upper="{upper:.9g}" velocity="{j.velocity:.9g}" effort="{j.effort:.9g}"/>\n')
        out.append("  </joint>\n")
    out.append("</robot>\n")
    return "".join(out), meshes


def _fingerprint() -> str:
    h = hashlib.sha256()
    for mod in (F.__file__, __file__):
        h.update(Path(mod).read_bytes())
    return h.hexdigest()[:12]


def cache_root() -> Path:
    return Path(os.environ.get("ROBOSEEK_CACHE", Path.home() / ".cache" / "roboseek_ms"))


def ensure_robot_files(uid: str, variant: str = "full") -> str:
    """Path of the URDF for robot ``uid``, generating it (atomically) when missing.

    ``variant``: ``"full"`` (visuals and collisions) or ``"kinematics"`` (no collision shapes)."""
    if variant not in ("full", "kinematics"):
        raise ValueError(f"unknown URDF variant {variant!r}; valid: ['full', 'kinematics']")
    if uid not in SPECS:
        raise KeyError(f"unknown robot uid {uid!r}; valid: {sorted(SPECS)}")
    target = cache_root() / "robots" / f"{uid}-{_fingerprint()}"
    urdf = target / f"{uid}.urdf"
    wanted = urdf if variant == "full" else target / f"{uid}.kinematics.urdf"
    if wanted.exists():
        return str(wanted)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_dir(target)
    try:
        text, meshes = urdf_text(SPECS[uid]())
        for rel, mesh in meshes.items():
            (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
            mesh.export(tmp / rel)
        (tmp / f"{uid}.urdf").write_text(text)
        (tmp / f"{uid}.kinematics.urdf").write_text(urdf_text(SPECS[uid](), collisions=False)[0])
        try:
            os.rename(tmp, target)
        except OSError:  # another process won the race: use its files
            if not urdf.exists():
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return str(wanted)

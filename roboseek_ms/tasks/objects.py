"""Models of what a task needs of an object's package, whatever its link and joint names: a
drawer (a prismatic joint), a door (a revolute joint), and the link collision vertices that
shaped rewards measure against.

They read a package (ground-truth or reconstructed) once, at env construction; they hold geometry
in the package's own frames and never read the simulator.
"""

from __future__ import annotations

import os

import numpy as np
import trimesh
import torch
from mani_skill.utils.structs.pose import Pose
from scipy.spatial.transform import Rotation

DOWN_QUAT = (0.0, 1.0, 0.0, 0.0)
"""wxyz: the TCP pointing straight down (its z along -z of the world)."""
HANDLE_ALIASES = ("handle", "moving_front")
"""A drawer's handle keypoint: the library names it ``handle``, a reconstruction ``moving_front``."""


def surface_points(pkg: dict, link: str | None = None, n: int = 2048) -> np.ndarray:
    """[n, 3] points spread over the collision surface of ``link`` (default: the package's first
    link), in the link's frame, the same ones every time: what a shaped reward measures the
    distance to the object's surface against (hull vertices alone lie only at corners)."""
    links = pkg["links"]
    lk = links[0] if link is None else next(x for x in links if x["name"] == link)
    mesh = trimesh.util.concatenate([trimesh.load(os.path.join(pkg["root"], rel), force="mesh")
                                     for rel in lk["collision_parts"]])
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=0)
    return np.asarray(pts, dtype=np.float32)


class DrawerModel:
    """What the task needs of a drawer package, whatever its link and joint names: the prismatic
    joint, its moving link, the axis (moving link frame), the tray box (moving link frame) and the
    handle / inside keypoints."""

    def __init__(self, pkg: dict):
        joints = [j for j in pkg.get("joints", []) if j["type"] == "prismatic"]
        if not joints:
            raise ValueError(f"{pkg['root']}: the drawer package has no prismatic joint")
        j = joints[0]
        self.joint_name, self.link_name, self.parent_name = j["name"], j["child"], j["parent"]
        axis = np.asarray(j["axis"], dtype=float)
        self.axis = axis / np.linalg.norm(axis)
        self.limits = tuple(map(float, j["limits"]))
        link = next(lk for lk in pkg["links"] if lk["name"] == self.link_name)
        parts = [trimesh.load(os.path.join(pkg["root"], rel), force="mesh").vertices for rel in link["collision_parts"]]
        # the tray: the moving link's parts without those that stick out at the front (the handle);
        # "front" is where the drawer moves to when it opens
        front = np.array([float((v @ self.axis).max()) for v in parts])
        body = np.concatenate([v for v, f in zip(parts, front) if f <= np.median(front) + 0.005])
        handle = [v for v, f in zip(parts, front) if f > np.median(front) + 0.005]
        # the handle's bar runs across the front, level: its half length along that direction
        across = np.cross([0.0, 0.0, 1.0], self.axis)
        across /= max(np.linalg.norm(across), 1e-9)
        self.bar_axis = across
        self.bar_half_length = (float(np.ptp(np.concatenate(handle) @ across)) / 2 if handle else 0.0)
        self.link_vertices = np.concatenate(parts).astype(np.float32)  # the moving link's hulls
        lo, hi = body.min(0), body.max(0)
        self.body_front = float((body @ self.axis).max())  # the front face, along the opening axis
        margin = 0.01
        self.tray_lo = lo + margin
        self.tray_hi = hi - margin
        self.tray_lo[2], self.tray_hi[2] = lo[2], hi[2] + 0.02
        kps = pkg["keypoints"]
        self.keypoints: dict[str, tuple[str, np.ndarray, np.ndarray]] = {}
        for name, kp in kps.items():
            quat = kp.get("orientation")
            if quat is None:  # a reconstructed package: positions only
                quat = self.handle_grasp_quat() if name in HANDLE_ALIASES else DOWN_QUAT
            self.keypoints[name] = (kp["link"], np.asarray(kp["position"], float), np.asarray(quat, float))
        # where the handle sits in the root (carcass) frame with the drawer closed
        hk = next((self.keypoints[n] for n in HANDLE_ALIASES if n in self.keypoints), None)
        self.handle_in_root = np.zeros(3)
        if hk is not None:
            self.handle_in_root = hk[1] + (np.asarray(j["origin"]["xyz"], float) if hk[0] == self.link_name else 0.0)
        # how far the handle stands out of the front face
        self.handle_depth = max(0.0, float(hk[1] @ self.axis) - self.body_front) if hk is not None else 0.0
        if "inside" not in self.keypoints:  # a reconstructed drawer: the tray's centre, 3 cm above its floor
            c = (lo + hi) / 2
            c[2] = lo[2] + 0.03
            self.keypoints["inside"] = (self.link_name, c, np.asarray(DOWN_QUAT))

    def handle_grasp_quat(self) -> tuple[float, float, float, float]:
        """The TCP orientation (moving link frame, wxyz) that grasps a handle from the front: the
        approach axis (TCP z) into the drawer, against the opening axis; the TCP's y up, so that
        the fingers close vertically around a horizontal handle (the library's own handle
        orientation for an axis along -x)."""
        z = -self.axis
        y = np.array([0.0, 0.0, 1.0]) - z[2] * z
        y /= np.linalg.norm(y)
        x = np.cross(y, z)
        qx, qy, qz, qw = Rotation.from_matrix(np.stack([x, y, z], -1)).as_quat()
        return (float(qw), float(qx), float(qy), float(qz))


class DoorModel:
    """What a task needs of a hinged door's package (an oven's bottom-hinged door, a microwave's
    side-hinged one), whatever its link and joint names: the revolute joint, its moving link, the
    hinge axis and origin (parent frame), the range, and the door link's keypoints. ``point_at``
    carries a door-link point to a door angle, in the parent (carcass) frame."""

    def __init__(self, pkg: dict):
        joints = [j for j in pkg.get("joints", []) if j["type"] == "revolute"]
        if not joints:
            raise ValueError(f"{pkg['root']}: the door package has no revolute joint")
        j = joints[0]
        self.joint_name, self.link_name, self.parent_name = j["name"], j["child"], j["parent"]
        axis = np.asarray(j["axis"], dtype=float)
        self.axis = axis / np.linalg.norm(axis)
        self.origin = np.asarray(j["origin"]["xyz"], dtype=float)
        if any(abs(float(a)) > 1e-9 for a in j["origin"].get("rpy", (0.0, 0.0, 0.0))):
            raise ValueError(f"{pkg['root']}: joint {self.joint_name!r}: origin rpy {j['origin']['rpy']}; "
                             f"the door model takes a joint frame aligned with its parent's")
        self.limits = tuple(map(float, j["limits"]))
        self.keypoints: dict[str, tuple[str, np.ndarray, np.ndarray]] = {}
        for name, kp in pkg["keypoints"].items():
            quat = kp.get("orientation") or DOWN_QUAT
            self.keypoints[name] = (kp["link"], np.asarray(kp["position"], float), np.asarray(quat, float))
        if "inside" not in self.keypoints:  # a reconstruction: the carcass's middle, 7 cm up
            pts = surface_points(pkg, self.parent_name)
            c = (pts.min(0) + pts.max(0)) / 2
            c[2] = pts.min(0)[2] + 0.07
            self.keypoints["inside"] = (self.parent_name, c, np.asarray(DOWN_QUAT))

    def rotation(self, angle: float) -> np.ndarray:
        """[3, 3] the door link's rotation in the parent frame at ``angle`` rad."""
        return Rotation.from_rotvec(self.axis * float(angle)).as_matrix()

    def point_at(self, point, angle: float) -> np.ndarray:
        """A door-link point [3] where it is at door ``angle`` rad, in the parent frame."""
        return self.origin + self.rotation(angle) @ np.asarray(point, float)


class DoorTask:
    """What a task with a hinged door shares (Oven Placing, Microwave Placing): the door's angle
    read and set. Expects ``DOOR_ASSET`` (the name of the articulation's attribute) and
    ``_door_qidx`` on the task env."""

    DOOR_ASSET: str = ""

    @property
    def door_angle(self) -> torch.Tensor:
        return getattr(self, self.DOOR_ASSET).get_qpos()[:, self._door_qidx]

    def set_door_angle(self, angle) -> None:
        """Teleport the door to ``angle`` rad (scalar or [N]), at rest (scripted states and tests)."""
        art = getattr(self, self.DOOR_ASSET)
        q = torch.as_tensor(angle, dtype=torch.float32, device=self.device).reshape(-1).expand(self.num_envs)
        qpos = art.get_qpos().clone()
        qpos[:, self._door_qidx] = q
        art.set_qpos(qpos)
        art.set_qvel(torch.zeros_like(qpos))


class DrawerTask:
    """What a task with a drawer cabinet and a banana shares (Drawer Placing, Drawer Pick-Out): the
    drawer's opening read and set, and its pull axis in the world. Expects ``cabinet``,
    ``drawer_link``, ``_drawer_qidx``, ``drawer_model`` and ``banana`` on the task env."""

    @property
    def drawer_opening(self) -> torch.Tensor:
        return self.cabinet.get_qpos()[:, self._drawer_qidx]

    def set_drawer_opening(self, opening, carry_banana: bool = False) -> None:
        """Teleport the drawer to ``opening`` metres (scalar or [N]), at rest; with
        ``carry_banana`` the banana moves with it (scripted states and tests)."""
        q = torch.as_tensor(opening, dtype=torch.float32, device=self.device).reshape(-1).expand(self.num_envs)
        before = self.drawer_link.pose.p.clone()
        qpos = self.cabinet.get_qpos().clone()
        qpos[:, self._drawer_qidx] = q
        self.cabinet.set_qpos(qpos)
        self.cabinet.set_qvel(torch.zeros_like(qpos))
        if carry_banana:
            shift = self.drawer_link.pose.p - before
            pose = self.banana.pose
            self.banana.set_pose(Pose.create_from_pq(p=pose.p + shift, q=pose.q))
            self.banana.set_linear_velocity(torch.zeros(self.num_envs, 3, device=self.device))
            self.banana.set_angular_velocity(torch.zeros(self.num_envs, 3, device=self.device))

    def _drawer_axis_world(self) -> torch.Tensor:
        rot = self.drawer_link.pose.to_transformation_matrix()[:, :3, :3]
        return rot @ torch.as_tensor(self.drawer_model.axis, dtype=torch.float32, device=self.device)

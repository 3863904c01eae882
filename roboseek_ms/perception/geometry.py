"""Orientation of a perceived keypoint from the point cloud around it (one trial's RGB-D view).

A VLM's answer is a pixel; lifted with depth it is a 3-D point. How the hand should meet the
object there follows from the local geometry, which the robot's own camera sees:

- :func:`front_quat`: approach against the normal of the surface around the point (a plane fit),
  level, the TCP's y up: a handle on a cabinet's front; pitched down by the step's ``tilt``
  where the robot reaches no level approach (:func:`pitched`);
- ``front_across``: the same approach with the TCP's y level, the fingers closing horizontally
  (a vertical bar, an upright object seen from its face); pitched down by ``tilt`` about that
  closing axis (:func:`front_across_quat`);
- :func:`top_down_across_quat`: the TCP pointing down, the fingers closing across the long axis
  of what lies on the table around the point (the principal axis of those points);
- ``down``: pointing down, no yaw;
- :func:`side_quat`: approach level from the robot's base toward the point, the TCP's x down, the
  fingers closing level across what is there (a cup grasped from its side).
Quaternions are wxyz, world frame; the TCP's z is its approach axis, its y the closing axis.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from roboseek_ms.perception.camera import CameraView, PerceptionError, PerceptionFailure

DOWN = np.array([0.0, 1.0, 0.0, 0.0])


def view_points(view: CameraView) -> np.ndarray:
    """[M, 3] world points of every pixel with a depth reading."""
    h, w = view.depth.shape
    v, u = np.nonzero(view.depth > 0)
    z = view.depth[v, u].astype(float)
    K = view.K
    x = (u + view.pixel_center - K[0, 2]) / K[0, 0] * z
    y = (v + view.pixel_center - K[1, 2]) / K[1, 1] * z
    cam = np.stack([x, y, z], -1)
    T = view.cam_to_world
    return cam @ T[:3, :3].T + T[:3, 3]


def _near(points: np.ndarray, at: np.ndarray, radius: float, what: str) -> np.ndarray:
    near = points[np.linalg.norm(points - at, axis=-1) <= radius]
    if len(near) < 10:
        raise PerceptionFailure(f"{what}: only {len(near)} depth points within {radius} m of {np.round(at, 3).tolist()}")
    return near


def _quat(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    qx, qy, qz, qw = Rotation.from_matrix(np.stack([x, y, z], -1)).as_quat()
    return np.array([qw, qx, qy, qz])


def front_quat(points: np.ndarray, at: np.ndarray, base: np.ndarray | None = None, radius: float = 0.08) -> np.ndarray:
    """Approach against the surface normal around ``at`` (the normal that faces the robot's base),
    kept level, the TCP's y up."""
    base = np.zeros(3) if base is None else np.asarray(base, dtype=float)
    near = _near(points, at, radius, "front_quat")
    c = near - near.mean(0)
    n = np.linalg.eigh(c.T @ c)[1][:, 0]
    if n @ (base - at) < 0:
        n = -n
    z = -n
    z[2] = 0.0
    if np.linalg.norm(z) < 1e-6:
        raise PerceptionFailure(f"front_quat: the surface at {np.round(at, 3).tolist()} faces up; no front to approach")
    z /= np.linalg.norm(z)
    y = np.array([0.0, 0.0, 1.0])
    return _quat(np.cross(y, z), y, z)


def front_across_quat(points: np.ndarray, at: np.ndarray, base: np.ndarray | None = None, radius: float = 0.08,
                      tilt: float = 0.0) -> np.ndarray:
    """:func:`front_quat`'s approach with the fingers closing level (the TCP's y = up x approach),
    the approach pitched ``tilt`` rad down about that closing axis."""
    q = front_quat(points, at, base, radius)
    qx, qy, qz, qw = (Rotation.from_quat([q[1], q[2], q[3], q[0]]) * Rotation.from_rotvec([0.0, 0.0, -np.pi / 2])
                      * Rotation.from_rotvec([0.0, tilt, 0.0])).as_quat()
    return np.array([qw, qx, qy, qz])


def top_down_across_quat(points: np.ndarray, at: np.ndarray, table_z: float = 0.0, radius: float = 0.1,
                         min_height: float = 0.005) -> np.ndarray:
    """Pointing down, the TCP's x along the long axis of the points on the table within
    ``radius`` (xy) of ``at`` (so that the fingers close across it); the yaw taken within +-90
    degrees."""
    xy = np.linalg.norm(points[:, :2] - at[:2], axis=-1) <= radius
    near = points[xy & (points[:, 2] > table_z + min_height)]
    if len(near) < 10:
        raise PerceptionFailure(f"top_down_across_quat: only {len(near)} points above the table near "
                              f"{np.round(at, 3).tolist()}")
    c = near[:, :2] - near[:, :2].mean(0)
    d = np.linalg.eigh(c.T @ c)[1][:, -1]
    if d[0] < 0:
        d = -d
    yaw = np.arctan2(d[1], d[0])
    return np.array([0.0, np.cos(yaw / 2), np.sin(yaw / 2), 0.0])  # yaw about z, then DOWN


def side_quat(at: np.ndarray, base: np.ndarray | None = None, tilt: float = 0.0) -> np.ndarray:
    """Approach along the line from the base to ``at``, pitched ``tilt`` rad down about the closing
    axis, the TCP's x pointing down (at ``tilt`` 0), its y (the closing axis) level: the fingers
    close across an upright object's width."""
    base = np.zeros(3) if base is None else np.asarray(base, dtype=float)
    z = np.asarray(at, dtype=float) - base
    z[2] = 0.0
    if np.linalg.norm(z) < 1e-6:
        raise PerceptionFailure(f"side_quat: the point {np.round(at, 3).tolist()} lies over the base; no side to approach")
    z /= np.linalg.norm(z)
    x = np.array([0.0, 0.0, -1.0])
    y = np.cross(z, x)
    c, s = np.cos(tilt), np.sin(tilt)
    return _quat(c * x - s * z, y, s * x + c * z)


def snap_to_object(view: CameraView, at: np.ndarray, table_z: float = 0.0, radius: float = 0.03,
                   min_height: float = 0.005) -> np.ndarray:
    """A lifted point that landed on the table (a pixel just off a small object's edge) moved to
    the nearest depth point above the table within ``radius``; a point above the table as it is."""
    if at[2] > table_z + min_height:
        return at
    pts = view_points(view)
    above = pts[pts[:, 2] > table_z + min_height]
    d = np.linalg.norm(above - at, axis=-1) if len(above) else np.zeros(0)
    if not len(d) or d.min() > radius:
        return at
    return above[int(np.argmin(d))]


def pitched(q: np.ndarray, tilt: float) -> np.ndarray:
    """wxyz ``q`` turned by ``tilt`` rad about its own x: a ``front`` approach pitched down (the TCP's
    x runs along the bar)."""
    qx, qy, qz, qw = (Rotation.from_quat([q[1], q[2], q[3], q[0]]) * Rotation.from_rotvec([tilt, 0.0, 0.0])).as_quat()
    return np.array([qw, qx, qy, qz])


def orientation(rule: str, view: CameraView, at: np.ndarray, base: np.ndarray | None = None,
                tilt: float = 0.0) -> np.ndarray:
    """The orientation (wxyz) of a keypoint at ``at`` by ``rule`` (module docstring); ``front`` with
    its approach pitched ``tilt`` rad down from the horizontal (the robot's reach: the Piper reaches
    no level approach at a drawer handle's height)."""
    if rule == "down":
        return DOWN.copy()
    if rule == "side":
        return side_quat(at, base, tilt)
    pts = view_points(view)
    if rule == "front":
        q = front_quat(pts, at, base)
        return pitched(q, tilt) if tilt else q
    if rule == "front_across":
        return front_across_quat(pts, at, base, tilt=tilt)
    if rule == "top_down_across":
        return top_down_across_quat(pts, at)
    raise PerceptionError(f"unknown orientation rule {rule!r}; valid: ['front', 'front_across', 'top_down_across', "
                          f"'down', 'side']")

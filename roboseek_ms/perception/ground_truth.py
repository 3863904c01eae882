"""Ground truth read off an object package: its semantic keypoints and its other parts, in the world.

Only the judge, the VLM stand-in (which projects ground truth with the true camera, then adds its
error model) and the sim world's own bookkeeping read these; a method in proxy-real never does
(DESIGN.md, "The boundary").
"""

from __future__ import annotations

import os

import numpy as np

from roboseek_ms.reconstruct.package import link_poses
from roboseek_ms.utils.geometry import wxyz_to_xyzw, xyzw_to_wxyz


def package_keypoints(pkg: dict, root_pose=None, qpos: dict | None = None) -> dict[str, tuple[np.ndarray, np.ndarray | None]]:
    """World semantic keypoints ``{name: (position [3], quat wxyz [4] | None)}`` of a package (dict
    from ``read_package``) placed at ``root_pose`` (4x4) with joint values ``qpos``."""
    from scipy.spatial.transform import Rotation

    poses = link_poses(pkg, root_pose, qpos)
    out = {}
    for name, kp in pkg.get("keypoints", {}).items():
        T = poses[kp["link"]]
        pos = T[:3, :3] @ np.asarray(kp["position"], float) + T[:3, 3]
        quat = None
        if kp.get("orientation") is not None:
            R = Rotation.from_matrix(T[:3, :3]) * Rotation.from_quat(wxyz_to_xyzw(np.asarray(kp["orientation"], float)))
            quat = xyzw_to_wxyz(R.as_quat())
        out[name] = (pos, quat)
    return out


def package_distractors(pkg: dict, root_pose=None, qpos: dict | None = None,
                        min_distance: float = 0.02) -> dict[str, list[np.ndarray]]:
    """Other parts of the object, per keypoint: the other keypoints and the centres of the collision
    parts, world frame, leaving out those within ``min_distance`` of the keypoint itself. The oracle
    projects and lifts them, so an interior part centre becomes the surface point in front of it,
    as a VLM pointing at the wrong part would give."""
    import trimesh

    poses = link_poses(pkg, root_pose, qpos)
    centres = []
    for link in pkg["links"]:
        T = poses[link["name"]]
        for rel in link["collision_parts"]:
            c = trimesh.load(os.path.join(pkg["root"], rel), force="mesh").bounds.mean(0)
            centres.append(T[:3, :3] @ c + T[:3, 3])
    kps = package_keypoints(pkg, root_pose, qpos)
    out = {}
    for name, (pos, _) in kps.items():
        cands = [p for n, (p, _) in kps.items() if n != name] + centres
        out[name] = [p for p in cands if np.linalg.norm(p - pos) >= min_distance]
    return out

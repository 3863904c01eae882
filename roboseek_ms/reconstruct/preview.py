"""``--preview PNG``: the reconstructed packages beside the ground truth, rendered offscreen.

Each column is one world (reconstruction, and the ground truth when the capture has one), each row
one viewpoint; packages are placed by their ``capture_pose`` and the ground truth by its scene
poses and joint values, so the two columns line up.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from roboseek_ms.reconstruct.capture import (
    CV_TO_SAPIEN,
    _add_package_visuals,
    _table,
    link_poses,
    look_at,
    make_camera,
    object_bounds,
)
from roboseek_ms.reconstruct.package import read_package
from roboseek_ms.utils.io import save_atomic


def render_packages(items: list[tuple[str, np.ndarray, dict]], views: list[np.ndarray], width: int = 480,
                    height: int = 360, fovy_deg: float = 50.0) -> list[np.ndarray]:
    """RGB images (uint8) of packages ``(dir, root pose 4x4, qpos)`` on a table from OpenCV
    ``cam_to_world`` views."""
    import sapien


    scene = sapien.Scene()
    scene.set_ambient_light([0.45, 0.45, 0.45])
    scene.add_directional_light([0.3, 0.2, -1.0], [0.8, 0.8, 0.78], shadow=False)
    _table(scene)
    for d, pose, qpos in items:
        pkg = read_package(d)
        _add_package_visuals(scene, pkg, link_poses(pkg, pose, qpos))
    cam = make_camera(scene, width, height, math.radians(fovy_deg), 0.02, 10.0)
    out = []
    for T in views:
        cam.entity.set_pose(sapien.Pose(T @ CV_TO_SAPIEN))
        scene.update_render()
        cam.take_picture()
        out.append(np.clip(cam.get_picture("Color")[..., :3] * 255 + 0.5, 0, 255).astype(np.uint8))
    return out


def write_preview(png: str | Path, reconstructed: list[tuple[str, np.ndarray, dict]],
                  ground_truth: list[tuple[str, np.ndarray, dict]] | None = None) -> Path:
    """Compose a labelled grid (rows: views; columns: reconstruction, ground truth) into ``png``."""
    import cv2



    bounds = []
    for d, pose, qpos in reconstructed + (ground_truth or []):
        pkg = read_package(d)
        bounds.append(object_bounds(pkg, link_poses(pkg, pose, qpos)))
    lo, hi = np.min([b[0] for b in bounds], 0), np.max([b[1] for b in bounds], 0)
    c = (lo + hi) / 2
    r = max(0.3, 1.4 * float(np.linalg.norm(hi - lo)))
    views = [look_at(c + r * np.array([-0.75, -0.45, 0.55]), c), look_at(c + r * np.array([0.55, 0.6, 0.6]), c)]
    cols = [("reconstruction", reconstructed)] + ([("ground truth", ground_truth)] if ground_truth else [])
    grid = []
    for label, items in cols:
        imgs = render_packages(items, views)
        for im in imgs:
            cv2.putText(im, label, (10, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (20, 20, 20), 2, cv2.LINE_AA)
        grid.append(np.concatenate(imgs, 0))
    img = np.concatenate(grid, 1)
    png = Path(png)

    def write(tmp):
        if not cv2.imwrite(str(tmp), img[..., ::-1]):
            raise OSError(f"{png}: could not write the PNG")

    save_atomic(write, png)
    return png

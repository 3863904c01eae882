"""Camera geometry of one RGB-D view: projection, pixel lookup, lifting a pixel to 3-D with
depth, viewing rays.

Conventions: camera axes are OpenCV's (x right, y down, z forward), ``cam_to_world`` a 4x4 rigid
transform from those axes to the world; pixel coordinates ``uv`` are continuous (column, row), the
pixel in column ``i`` covering ``[i, i+1)`` when ``pixel_center = 0.5`` (SAPIEN's intrinsics) and
centred on ``i`` when it is 0.0 (an OpenCV calibration); ``depth`` is the camera z in metres, 0 = no
reading. :func:`lift` is described in :mod:`roboseek_ms.perception.priors`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

_EDGE_REL = 0.03
"""Neighbouring window medians further apart than this fraction of depth straddle a depth edge."""


class PerceptionError(ValueError):
    """Bad input to a keypoint prior: names the pixel, keypoint, file or key and what is wrong."""


class PerceptionFailure(PerceptionError):
    """Perception found nothing to go on in this view (too few depth points, no surface to
    approach): the robot stops there; the harness records a failed trial, not a crash."""


# ------------------------------------------------------------------------------------- camera


@dataclass
class CameraView:
    """One RGB-D image of a task camera."""

    rgb: np.ndarray
    """[H, W, 3] uint8."""
    depth: np.ndarray
    """[H, W] float32 metres (camera z), 0 = no reading (non-finite readings become 0)."""
    K: np.ndarray
    """[3, 3] intrinsics, pixels."""
    cam_to_world: np.ndarray
    """[4, 4], OpenCV camera axes (x right, y down, z forward)."""
    pixel_center: float = 0.5
    """Where pixel ``i``'s centre lies: ``i + pixel_center`` (0.5 for SAPIEN renders, 0.0 for OpenCV calibrations)."""

    def __post_init__(self):
        depth = np.asarray(self.depth, dtype=np.float32)
        if depth.ndim != 2:
            raise PerceptionError(f"CameraView: depth must be [H, W], got shape {depth.shape}")
        self.depth = np.where(np.isfinite(depth) & (depth > 0), depth, np.float32(0.0))
        rgb = np.asarray(self.rgb)
        if rgb.shape != (*depth.shape, 3) or rgb.dtype != np.uint8:
            raise PerceptionError(f"CameraView: rgb must be uint8 [{depth.shape[0]}, {depth.shape[1]}, 3] like the "
                                  f"depth, got {rgb.dtype} {rgb.shape}")
        self.rgb = rgb
        K = np.asarray(self.K, dtype=float)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise PerceptionError(f"CameraView: K must be a 3x3 matrix with positive focal lengths, got {self.K!r}")
        self.K = K
        T = np.asarray(self.cam_to_world, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)) or abs(np.linalg.det(T[:3, :3]) - 1) > 1e-3:
            raise PerceptionError(f"CameraView: cam_to_world must be a 4x4 rigid transform, got {self.cam_to_world!r}")
        self.cam_to_world = T

    @property
    def width(self) -> int:
        return int(self.depth.shape[1])

    @property
    def height(self) -> int:
        return int(self.depth.shape[0])

    @property
    def center(self) -> np.ndarray:
        """Camera centre, world frame."""
        return self.cam_to_world[:3, 3].copy()

    @classmethod
    def from_frame(cls, frame, K, pixel_center: float = 0.0) -> CameraView:
        """From a capture :class:`~roboseek_ms.reconstruct.capture.Frame` and the capture's ``K``."""
        return cls(frame.color, frame.depth, K, frame.cam_to_world, pixel_center)

    @classmethod
    def from_capture(cls, capture, frame: int | str = 0, pixel_center: float = 0.0) -> CameraView:
        """Frame ``frame`` (an index or a frame id) of a loaded capture (``load_capture(dir)``)."""
        if isinstance(frame, str):
            found = [f for f in capture.frames if f.id == frame]
            if not found:
                raise PerceptionError(f"{capture.root}: no frame {frame!r}; frames: {[f.id for f in capture.frames]}")
            return cls.from_frame(found[0], capture.K, pixel_center)
        return cls.from_frame(capture.frames[frame], capture.K, pixel_center)


def _fmt_px(u: float, v: float) -> str:
    return f"({round(float(u), 2)!r}, {round(float(v), 2)!r})"


def project(points_world, view: CameraView) -> tuple[np.ndarray, np.ndarray]:
    """World points [N, 3] -> pixel coordinates ``uv`` [N, 2] (float) and camera depth ``z`` [N].
    Points at or behind the camera plane (``z <= 0``) get NaN ``uv``. A single point [3] gives [2], []."""
    p = np.asarray(points_world, dtype=float)
    single = p.ndim == 1
    p = np.atleast_2d(p)
    if p.shape[-1] != 3:
        raise PerceptionError(f"project: points must be [N, 3], got shape {np.shape(points_world)}")
    T = view.cam_to_world
    pc = (p - T[:3, 3]) @ T[:3, :3]  # R^T (p - t), row-wise
    z = pc[:, 2]
    h = pc @ view.K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = h[:, :2] / h[:, 2:3]
    uv[z <= 0] = np.nan
    return (uv[0], z[0]) if single else (uv, z)


def pixel_index(uv, view: CameraView) -> tuple[int, int]:
    """(column, row) of the pixel containing ``uv``; raises the off-image error."""
    u, v = float(uv[0]), float(uv[1])
    if not (math.isfinite(u) and math.isfinite(v)):
        raise PerceptionError(f"keypoint prior: pixel {_fmt_px(u, v)} lies outside the {view.width}x{view.height} image")
    i = math.floor(u - view.pixel_center + 0.5)
    j = math.floor(v - view.pixel_center + 0.5)
    if not (0 <= i < view.width and 0 <= j < view.height):
        raise PerceptionError(f"keypoint prior: pixel {_fmt_px(u, v)} lies outside the {view.width}x{view.height} image")
    return i, j


def _window_median(depth: np.ndarray, i: int, j: int, window: int) -> float | None:
    h, w = depth.shape
    win = depth[max(j - window, 0):min(j + window + 1, h), max(i - window, 0):min(i + window + 1, w)]
    valid = win[win > 0]
    return float(np.median(valid)) if valid.size else None


def lift(uv, view: CameraView, window: int = 2) -> np.ndarray:
    """Pixel coordinates [N, 2] -> world points [N, 3] on the depth image (see the module docstring).
    A single pixel [2] gives [3]. Raises :class:`PerceptionError` (a ``ValueError``) for a pixel
    outside the image or without a valid depth reading within ``window`` pixels."""
    if int(window) != window or window < 0:
        raise PerceptionError(f"lift: window must be an integer >= 0, got {window!r}")
    window = int(window)
    a = np.asarray(uv, dtype=float)
    single = a.ndim == 1
    a = np.atleast_2d(a)
    if a.shape[-1] != 2:
        raise PerceptionError(f"lift: uv must be [N, 2], got shape {np.shape(uv)}")
    Kinv = np.linalg.inv(view.K)
    T = view.cam_to_world
    out = np.empty((len(a), 3))
    for n, (u, v) in enumerate(a):
        i, j = pixel_index((u, v), view)
        m0 = _window_median(view.depth, i, j, window)
        if m0 is None:
            raise PerceptionError(f"keypoint prior: pixel {_fmt_px(u, v)} has no valid depth reading within "
                                  f"{window} px")
        # bilinear interpolation of inverse depth between the four surrounding pixel centres
        s, t = u - view.pixel_center, v - view.pixel_center
        i0, j0 = math.floor(s), math.floor(t)
        fs, ft = s - i0, t - j0
        meds, wts = [], []
        for di, dj, wt in ((0, 0, (1 - fs) * (1 - ft)), (1, 0, fs * (1 - ft)), (0, 1, (1 - fs) * ft), (1, 1, fs * ft)):
            ii = min(max(i0 + di, 0), view.width - 1)
            jj = min(max(j0 + dj, 0), view.height - 1)
            m = m0 if (ii, jj) == (i, j) else _window_median(view.depth, ii, jj, window)
            if m is not None and wt > 0:
                meds.append(m)
                wts.append(wt)
        z = m0
        if meds and max(meds) - min(meds) <= _EDGE_REL * m0:
            wts = np.asarray(wts) / np.sum(wts)
            z = 1.0 / float(np.dot(wts, 1.0 / np.asarray(meds)))
        ray = Kinv @ np.array([u, v, 1.0])
        p_cam = ray / ray[2] * z
        out[n] = T[:3, :3] @ p_cam + T[:3, 3]
    return out[0] if single else out


def viewing_ray(point_world, view: CameraView) -> np.ndarray:
    """Unit direction from the camera centre to a world point."""
    d = np.asarray(point_world, float) - view.center
    return d / max(float(np.linalg.norm(d)), 1e-12)


# ------------------------------------------------------------------------------------- priors

"""Keypoint priors: a 2D point on a task camera's image, lifted to 3D with depth, and the attention
space N(mu0, Sigma0) around it.

Conventions
-----------
- Camera axes are OpenCV's (x right, y down, z forward); ``cam_to_world`` is a 4x4 rigid transform
  from those axes to the world, as in capture folders (:mod:`roboseek_ms.reconstruct.capture`).
- Pixel coordinates ``uv`` are continuous ``(u, v) = (column, row)`` in pixels. By default
  (``CameraView.pixel_center = 0.5``) the pixel in column ``i``, row ``j`` covers ``[i, i+1) x [j, j+1)``
  and its centre is ``(i + 0.5, j + 0.5)``: that is what SAPIEN's intrinsics mean (a renderer's
  ``cx = W / 2`` is the image centre, on a pixel corner), so the image spans ``[0, W) x [0, H)``. For a
  real camera calibrated with OpenCV (pixel centres on integers) pass ``pixel_center=0.0``.
  Capture folders use OpenCV's convention (``roboseek capture`` shifts SAPIEN's principal point by
  half a pixel when it writes ``cameras.json``), so ``CameraView.from_frame`` and
  ``CameraView.from_capture`` default to ``pixel_center=0.0``.
- ``depth`` is the z coordinate in the camera frame (not the range along the ray), metres, 0 = no
  reading.
- Quaternions are ``wxyz`` (SAPIEN / ManiSkill), world frame.

Lifting (:func:`lift`) reads the depth of each of the four pixels around ``uv`` as the median of the
valid readings in a ``(2 window + 1)^2`` window (robust to dropouts and isolated outliers),
interpolates inverse depth bilinearly between them (exact on planes; near a depth edge, where the four
disagree, the nearest pixel's median is taken instead, never a blend of the two sides), and
back-projects the ray through ``uv`` with ``K`` and ``cam_to_world``.

Priors (:class:`KeypointPrior`) propose a :class:`KeypointProposal` per semantic keypoint name:
:class:`NoisyOracle` (a stand-in for a VLM, from ground truth plus configured errors) and
:class:`FileProvider` (answers of a real VLM, e.g. Embodied-R1's ``<point>[[x, y]]</point>``, saved in
a JSON file). :func:`prior_to_attention_space` turns a proposal into ``N(mu0, Sigma0)``.
"""

from __future__ import annotations

import json
import math
import os
import re
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from roboseek_ms.perception.camera import (  # noqa: F401  (camera geometry, imported from here before)
    CameraView,
    PerceptionError,
    PerceptionFailure,
    _fmt_px,
    lift,
    pixel_index,
    project,
    viewing_ray,
)
from roboseek_ms.utils.geometry import wxyz_to_xyzw as _xyzw
from roboseek_ms.utils.geometry import xyzw_to_wxyz as _wxyz


@dataclass
class KeypointProposal:
    """A prior's answer for one semantic keypoint."""

    name: str
    uv: np.ndarray | None
    """[2] pixel coordinates on the view it was proposed on (None: proposed in 3D without a view)."""
    point: np.ndarray
    """[3] world position."""
    quat: np.ndarray | None = None
    """[4] world orientation (wxyz), where the prior gives one."""
    wrong_part: bool = False
    """:class:`NoisyOracle` only: True where it answered with a distractor (another part)."""


class KeypointPrior(ABC):
    """Proposes semantic keypoints on a task camera's view."""

    @abstractmethod
    def propose(self, view: CameraView | None, names: Sequence[str]) -> list[KeypointProposal]:
        """One proposal per name, in order."""


def _unit_quat(q, what: str) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    if q.shape != (4,) or not np.all(np.isfinite(q)) or abs(np.linalg.norm(q) - 1) > 1e-3:
        raise PerceptionError(f"{what}: orientation must be a unit quaternion wxyz, got {q.tolist()!r}")
    return q / np.linalg.norm(q)


def _vec3(p, what: str) -> np.ndarray:
    p = np.asarray(p, dtype=float)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise PerceptionError(f"{what}: position must be 3 finite numbers, got {np.asarray(p).tolist()!r}")
    return p


class NoisyOracle(KeypointPrior):
    """A stand-in for a VLM, from ground-truth keypoints with configured errors.

    Image mode (``noise_3d=None``, the default), per keypoint:
      1. with probability ``wrong_part_prob`` the target is a distractor (uniformly one of
         ``distractors[name]``, other parts of the object), else the true keypoint;
      2. the target is projected into the view (it must lie in front of the camera and in the image);
      3. Gaussian pixel noise, std ``pixel_noise`` px per image axis (the pixel is then kept inside the
         image, as a VLM answers on the image);
      4. the pixel is lifted with the depth image (:func:`lift`), so the answer lies on the visible
         surface: for a keypoint inside an object (a carton's grasp centre), the surface in front of it;
      5. Gaussian noise of std ``depth_noise`` metres along the viewing ray.
    With all noise at 0 and no wrong part the answer is the visible surface point under the keypoint.

    3-D mode (``noise_3d`` = s metres): the image is not used; the answer is the target (step 1) plus
    Gaussian noise of std ``s`` per world axis. This is what ``--prior-noise METRES`` means: the
    standard deviation, per axis, of the oracle's 3D error. ``view`` may be None (``uv`` is then None;
    with a view, ``uv`` is the answer's projection).

    Orientation: the true keypoint orientation (also for a wrong part), rotated by a random rotation
    vector of std ``rot_noise`` radians per axis (in the keypoint's frame). The random stream starts at
    ``seed`` and goes on across calls.
    """

    def __init__(self, keypoints_world: Mapping[str, tuple], pixel_noise: float = 4.0, depth_noise: float = 0.005,
                 wrong_part_prob: float = 0.1, distractors: Mapping[str, Sequence] | None = None, seed: int = 0,
                 noise_3d: float | None = None, rot_noise: float = 0.0, window: int = 2):
        self.keypoints: dict[str, tuple[np.ndarray, np.ndarray | None]] = {}
        for name, value in keypoints_world.items():
            if isinstance(value, Mapping):
                pos, quat = value.get("position"), value.get("orientation")
            elif isinstance(value, (tuple, list)) and len(value) == 2:
                pos, quat = value
            else:
                pos, quat = value, None
            what = f"NoisyOracle: keypoint {name!r}"
            self.keypoints[name] = (_vec3(pos, what), None if quat is None else _unit_quat(quat, what))
        for label, x in (("pixel_noise", pixel_noise), ("depth_noise", depth_noise), ("rot_noise", rot_noise),
                         ("noise_3d", 0.0 if noise_3d is None else noise_3d)):
            if not (math.isfinite(float(x)) and float(x) >= 0):
                raise PerceptionError(f"NoisyOracle: {label} must be a finite number >= 0, got {x!r}")
        if not 0.0 <= float(wrong_part_prob) <= 1.0:
            raise PerceptionError(f"NoisyOracle: wrong_part_prob must be in [0, 1], got {wrong_part_prob!r}")
        self.distractors: dict[str, np.ndarray] = {}
        for name, pts in (distractors or {}).items():
            if name not in self.keypoints:
                raise PerceptionError(f"NoisyOracle: distractors for unknown keypoint {name!r}; "
                                      f"keypoints: {sorted(self.keypoints)}")
            arr = np.asarray(pts, dtype=float).reshape(-1, 3) if len(pts) else np.zeros((0, 3))
            if not np.all(np.isfinite(arr)):
                raise PerceptionError(f"NoisyOracle: distractors[{name!r}] must be finite world points")
            self.distractors[name] = arr
        self.pixel_noise, self.depth_noise = float(pixel_noise), float(depth_noise)
        self.wrong_part_prob = float(wrong_part_prob)
        self.noise_3d = None if noise_3d is None else float(noise_3d)
        self.rot_noise, self.window = float(rot_noise), int(window)
        self.rng = np.random.default_rng(seed)

    def _quat(self, quat: np.ndarray | None) -> np.ndarray | None:
        if quat is None or self.rot_noise == 0:
            return None if quat is None else quat.copy()
        from scipy.spatial.transform import Rotation

        R = Rotation.from_quat(_xyzw(quat)) * Rotation.from_rotvec(self.rng.normal(0.0, self.rot_noise, 3))
        return _wxyz(R.as_quat())

    def propose(self, view: CameraView | None, names: Sequence[str]) -> list[KeypointProposal]:
        out = []
        for name in names:
            if name not in self.keypoints:
                raise PerceptionError(f"NoisyOracle: no keypoint {name!r}; keypoints: {sorted(self.keypoints)}")
            pos, quat = self.keypoints[name]
            cands = self.distractors.get(name)
            wrong = cands is not None and len(cands) > 0 and self.rng.random() < self.wrong_part_prob
            target = cands[self.rng.integers(len(cands))] if wrong else pos
            if self.noise_3d is not None:
                point = target + self.rng.normal(0.0, self.noise_3d, 3)
                uv = None
                if view is not None:
                    uv, z = project(point, view)
                    uv = None if z <= 0 else uv
                out.append(KeypointProposal(name, uv, point, self._quat(quat), bool(wrong)))
                continue
            if view is None:
                raise PerceptionError("NoisyOracle: image mode needs a view (or set noise_3d for the 3-D mode)")
            uv0, z = project(target, view)
            what = f"distractor of keypoint {name!r}" if wrong else f"keypoint {name!r}"
            # a keypoint out of the image (an object knocked off the table, then looked for again)
            # is nothing the VLM stand-in can point at: a perception failure, which ends the
            # trial as failed, not the evaluation
            if z <= 0:
                raise PerceptionFailure(f"keypoint prior: {what} at {np.round(target, 4).tolist()} lies behind the camera")
            try:
                pixel_index(uv0, view)
            except PerceptionError as e:
                raise PerceptionFailure(f"{e} ({what} at {np.round(target, 4).tolist()} is out of view)") from None
            uv = uv0 + self.rng.normal(0.0, self.pixel_noise, 2)
            eps = 1e-6
            lo = np.array([view.pixel_center - 0.5, view.pixel_center - 0.5])
            uv = np.clip(uv, lo, lo + [view.width - eps, view.height - eps])
            point = lift(uv, view, self.window)
            point = point + self.rng.normal(0.0, self.depth_noise) * viewing_ray(point, view)
            out.append(KeypointProposal(name, uv, point, self._quat(quat), bool(wrong)))
        return out


# ------------------------------------------------------------------------------- file answers

_NUM = r"[-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?"
_PAIR = re.compile(rf"[\[\(]\s*({_NUM})\s*,\s*({_NUM})\s*[\]\)]")
_TAG = re.compile(r"<point>(.*?)</point>", re.DOTALL | re.IGNORECASE)
_RESERVED = ("points", "normalized", "scale", "orientations")


def parse_points(value) -> list[tuple[float, float]]:
    """The points of one answer: ``"<point>[[x, y], [x2, y2]]</point>"`` (Embodied-R1's style; text
    around the tags is ignored), the same without tags, ``[x, y]`` or ``[[x, y], ...]``. Raises
    ``ValueError`` saying what it got."""
    if isinstance(value, str):
        tags = _TAG.findall(value)
        if len(tags) > 1:
            raise ValueError(f"more than one <point>...</point> in {value!r}")
        body = tags[0] if tags else value
        pts = [(float(a), float(b)) for a, b in _PAIR.findall(body)]
        rest = _PAIR.sub("", body)
        if not pts or rest.strip(" \t\r\n[](),"):
            raise ValueError(f"expected '<point>[[x, y]]</point>' or '[[x, y], ...]', got {value!r}")
        return pts
    if isinstance(value, (list, tuple)):
        def num(x):
            return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)

        if len(value) == 2 and all(num(x) for x in value):
            return [(float(value[0]), float(value[1]))]
        if value and all(isinstance(p, (list, tuple)) and len(p) == 2 and all(num(x) for x in p) for p in value):
            return [(float(p[0]), float(p[1])) for p in value]
    raise ValueError(f"expected [x, y], [[x, y], ...] or '<point>[[x, y]]</point>', got {value!r}")


class FileProvider(KeypointPrior):
    """Keypoint answers saved in a JSON file, e.g. from a VLM such as Embodied-R1.

    Accepted layouts::

        {"points": {"grasp": [412, 230], "spout": [[300, 120], [310, 118]]}}
        {"grasp": "<point>[[412, 230]]</point>", "spout": "<point>[[300, 120], [310, 118]]</point>"}

    Options at the top level: ``"normalized": true`` (coordinates 0..1 across the image),
    ``"scale": 1000`` (Embodied-R1's 0..1000 convention; any positive scale S means 0..S across the
    image); otherwise pixels. ``"orientations": {name: [w, x, y, z]}`` optionally gives a world
    orientation per keypoint. Where an answer holds several points the first is taken, or
    ``points[index]``. Each point is lifted with the view's depth (:func:`lift`). The file is read and
    checked when the provider is made; errors name the file and the key.
    """

    def __init__(self, path: str | os.PathLike, index: int | None = None, window: int = 2):
        self.path = Path(path)
        self.index, self.window = index, int(window)
        p = self.path
        try:
            data = json.loads(p.read_text())
        except FileNotFoundError:
            raise PerceptionError(f"{p}: keypoint answer file not found") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise PerceptionError(f"{p}: not valid JSON ({e})") from None
        if not isinstance(data, dict):
            raise PerceptionError(f"{p}: expected a JSON object of keypoint answers, got {type(data).__name__}")
        normalized = data.get("normalized", False)
        if not isinstance(normalized, bool):
            raise PerceptionError(f"{p}: key 'normalized' must be true or false, got {normalized!r}")
        scale = data.get("scale")
        if scale is not None and (isinstance(scale, bool) or not isinstance(scale, (int, float))
                                  or not math.isfinite(scale) or scale <= 0):
            raise PerceptionError(f"{p}: key 'scale' must be a positive number (1000 for Embodied-R1), got {scale!r}")
        if normalized and scale not in (None, 1):
            raise PerceptionError(f"{p}: keys 'normalized' and 'scale' disagree (give one of them)")
        self.scale: float | None = 1.0 if normalized else (None if scale is None else float(scale))
        if "points" in data:
            raw = data["points"]
            if not isinstance(raw, dict):
                raise PerceptionError(f"{p}: key 'points' must be an object {{name: [x, y]}}, got {type(raw).__name__}")
            extra = sorted(set(data) - set(_RESERVED))
            if extra:
                raise PerceptionError(f"{p}: unknown key(s) {extra} beside 'points' (allowed: {list(_RESERVED)})")
            prefix = "points."
        else:
            raw = {k: v for k, v in data.items() if k not in _RESERVED}
            prefix = ""
        if not raw:
            raise PerceptionError(f"{p}: no keypoint answers")
        self.points: dict[str, list[tuple[float, float]]] = {}
        for name, value in raw.items():
            try:
                pts = parse_points(value)
            except ValueError as e:
                raise PerceptionError(f"{p}: key {prefix + name!r}: {e}") from None
            if self.scale is not None and any(not (0 <= c <= self.scale) for pt in pts for c in pt):
                raise PerceptionError(f"{p}: key {prefix + name!r}: coordinates {pts} outside 0..{self.scale:g}")
            self.points[name] = pts
        self.orientations: dict[str, np.ndarray] = {}
        ors = data.get("orientations", {})
        if not isinstance(ors, dict):
            raise PerceptionError(f"{p}: key 'orientations' must be an object {{name: [w, x, y, z]}}")
        for name, q in ors.items():
            if name not in self.points:
                raise PerceptionError(f"{p}: key {'orientations.' + name!r} names no keypoint; keypoints: {sorted(self.points)}")
            try:
                self.orientations[name] = _unit_quat(q, f"{p}: key {'orientations.' + name!r}")
            except (PerceptionError, TypeError, ValueError) as e:
                raise PerceptionError(str(e) if isinstance(e, PerceptionError) else
                                      f"{p}: key {'orientations.' + name!r}: expected [w, x, y, z], got {q!r}") from None

    def pixel(self, name: str, view: CameraView) -> np.ndarray:
        """The answer for ``name`` in the view's pixel coordinates."""
        if name not in self.points:
            raise PerceptionError(f"{self.path}: no answer for keypoint {name!r}; the file answers {sorted(self.points)}")
        pts = self.points[name]
        k = self.index or 0
        if not -len(pts) <= k < len(pts):
            raise PerceptionError(f"{self.path}: key {name!r}: index {k} out of range ({len(pts)} point(s))")
        x, y = pts[k]
        if self.scale is None:
            return np.array([x, y])
        o = view.pixel_center - 0.5  # the image spans [o, o + W) x [o, o + H)
        u = min(x / self.scale * view.width, np.nextafter(view.width, 0)) + o
        v = min(y / self.scale * view.height, np.nextafter(view.height, 0)) + o
        return np.array([u, v])

    def propose(self, view: CameraView | None, names: Sequence[str]) -> list[KeypointProposal]:
        if view is None:
            raise PerceptionError(f"{self.path}: FileProvider needs a view to lift its 2D answers")
        out = []
        for name in names:
            uv = self.pixel(name, view)
            try:
                point = lift(uv, view, self.window)
            except PerceptionError as e:
                raise PerceptionError(f"{self.path}: key {name!r}: {e}") from None
            q = self.orientations.get(name)
            out.append(KeypointProposal(name, uv, point, None if q is None else q.copy()))
        return out


# -------------------------------------------------------------------------- attention space


def _sigma(sigma, n: int, what: str) -> np.ndarray:
    try:
        s = np.asarray(sigma, dtype=float)
    except (TypeError, ValueError):
        s = None
    if s is None or s.ndim > 1 or s.size not in (1, n) or not np.all(np.isfinite(s)) or np.any(s <= 0):
        raise PerceptionError(f"{what} must be a positive number or {n} positive numbers, got {sigma!r}")
    return np.broadcast_to(s, (n,)).copy()


def _point_of(proposal_or_point) -> np.ndarray:
    if isinstance(proposal_or_point, KeypointProposal):
        return _vec3(proposal_or_point.point, f"keypoint {proposal_or_point.name!r}")
    return _vec3(proposal_or_point, "prior_to_attention_space")


def prior_to_attention_space(proposal_or_point, sigma) -> tuple[np.ndarray, np.ndarray]:
    """Position attention space N(mu0, Sigma0) around a prior: ``mu0`` = its point [3],
    ``Sigma0 = diag(sigma^2)`` [3, 3] (``sigma`` metres, one number or one per world axis)."""
    mu = _point_of(proposal_or_point)
    return mu, np.diag(_sigma(sigma, 3, "sigma") ** 2)


def prior_to_attention_pose(proposal_or_point, sigma, sigma_rot, quat=None) -> tuple[np.ndarray, np.ndarray]:
    """Pose attention space: with an orientation (``quat`` wxyz, or the proposal's), ``mu0`` [6] is
    ``[position, rotation vector]`` (the world rotation vector of the quaternion, taken with w >= 0 so
    its angle is at most pi) and ``Sigma0 = diag(sigma^2, sigma_rot^2)`` [6, 6] (metres, radians);
    without one, the position space of :func:`prior_to_attention_space`. :func:`pose_from_vector`
    turns a sample back into a position and a quaternion."""
    from scipy.spatial.transform import Rotation

    mu, cov = prior_to_attention_space(proposal_or_point, sigma)
    if quat is None and isinstance(proposal_or_point, KeypointProposal):
        quat = proposal_or_point.quat
    if quat is None:
        return mu, cov
    q = _unit_quat(quat, "prior_to_attention_pose")
    q = -q if q[0] < 0 else q
    rv = Rotation.from_quat(_xyzw(q)).as_rotvec()
    sr = _sigma(sigma_rot, 3, "sigma_rot")
    full = np.zeros((6, 6))
    full[:3, :3] = cov
    full[3:, 3:] = np.diag(sr ** 2)
    return np.concatenate([mu, rv]), full


def pose_from_vector(x) -> tuple[np.ndarray, np.ndarray]:
    """``[position, rotation vector]`` [6] -> (position [3], quat wxyz [4] with w >= 0)."""
    from scipy.spatial.transform import Rotation

    x = np.asarray(x, dtype=float)
    if x.shape != (6,):
        raise PerceptionError(f"pose_from_vector: expected 6 numbers [x, y, z, rx, ry, rz], got shape {x.shape}")
    return x[:3].copy(), _wxyz(Rotation.from_rotvec(x[3:]).as_quat())

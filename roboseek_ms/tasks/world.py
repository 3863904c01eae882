"""The two worlds a task runs in (DESIGN.md, "Two worlds"), and the reality gap of proxy-real.

- ``sim``: the scene built from reconstructed asset packages (``packages={name: dir}``); without
  them it is an error naming what is missing. All training and CEM happen here.
- ``library``: the ground-truth packages with the sim world's physics: for tests and for
  measurements that want exact geometry. Nothing a method reports may come from it unlabelled.
- ``proxy-real``: the ground-truth packages with physics of their own on the objects' side
  (:class:`ObjectGap`) and on the robot's side (:class:`RobotGap`), drawn anew each episode and
  recorded in ``world_params``. It stands in for the real robot; a method sees it only through the
  robot's sensors (:class:`roboseek_ms.execute.robot.RobotView`).
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, fields
from functools import lru_cache
from pathlib import Path

from roboseek_ms.reconstruct.objects import library_spec, write_library
from roboseek_ms.reconstruct.package import read_package
from roboseek_ms.utils.io import config_from_dict

WORLDS = ("sim", "library", "proxy-real")


def check_world(world: str, env_id: str = "") -> str:
    if world not in WORLDS:
        raise ValueError(f"{env_id + ': ' if env_id else ''}unknown world {world!r}; valid: {list(WORLDS)}")
    return world


def library_dir() -> Path:
    root = os.environ.get("ROBOSEEK_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "roboseek_ms")
    return Path(root) / "library"


@lru_cache(maxsize=None)
def _digest(category: str, seed: int) -> str:
    return library_spec(category, seed).provenance["digest"]


def library_packages(objects, seed: int = 0) -> dict[str, Path]:
    """The ground-truth packages of ``objects`` (library categories), written into
    :func:`library_dir` where missing, unreadable or written from another version of the library
    (its digest differs: a cache left by older code is rewritten, not used)."""

    out = library_dir()
    paths = {c: out / f"{c}_{seed}" for c in objects}
    stale = []
    for c, p in paths.items():
        try:
            ok = read_package(p)["provenance"].get("digest") == _digest(c, seed)
        except Exception:
            ok = False
        if not ok:
            stale.append(c)
    if stale:
        paths.update(write_library(out, seed=seed, categories=stale, overwrite=True))
    return paths


@dataclass(frozen=True)
class RobotGap:
    """The proxy-real robot's differences from the model every method trains on, drawn per episode
    (uniform in each range; ``latency_steps`` uniform over the integers in it). Off: ``RobotGap.none()``.

    Defaults and where they come from (assumptions where no datasheet gives a figure):
    - ``joint_friction`` N m and ``joint_damping`` N m s/rad added to each arm joint, ``armature``
      kg m^2: small harmonic-drive losses of the order that identification studies of 7-DoF arms
      report (a few tenths of N m of Coulomb friction); not a datasheet value.
    - ``pd_gain_scale``: the joint controller's stiffness and damping off by up to 25 %: the real
      controller is Kinova's/AgileX's own, not our PD model.
    - ``latency_steps``: 1-3 control steps (50-150 ms at 20 Hz) from command to motion, the range
      the project's issue asks for (a ROS command path plus the arm's low-level loop).
    - ``encoder_noise``: rad per joint reading; the Gen3's datasheet gives 0.1 mm repeatability at
      the end effector (about 1e-4 rad over its 0.9 m reach); 5e-4 rad leaves room for backlash.
    - ``camera_rot_error`` rad and ``camera_pos_error`` m: the extrinsic calibration off by a drawn
      rotation (std per axis) and translation (std per axis), typical residuals of a hand-eye
      calibration (about 0.5 degrees and 5 mm); the method is given the calibrated (wrong) pose.
    - ``depth_noise_coeff``: depth noise std = coeff * z^2 (m): the RealSense D435's RMS error grows
      with the square of the distance, about 2 % at 2 m in Intel's datasheet; 0.0025 z^2 is the
      project's capture model. ``depth_hole_prob``: the share of pixels with no reading.
    """

    joint_friction: tuple[float, float] = (0.0, 0.3)
    joint_damping: tuple[float, float] = (0.0, 0.5)
    armature: tuple[float, float] = (0.0, 0.05)
    pd_gain_scale: tuple[float, float] = (0.8, 1.25)
    latency_steps: tuple[int, int] = (1, 3)
    encoder_noise: float = 5e-4
    camera_rot_error: float = 0.008
    camera_pos_error: float = 0.005
    depth_noise_coeff: float = 0.0025
    depth_hole_prob: float = 0.01

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            vals = v if isinstance(v, tuple) else (v,)
            if any(float(x) < 0 for x in vals) or (isinstance(v, tuple) and (len(v) != 2 or v[0] > v[1])):
                raise ValueError(f"RobotGap.{f.name}: want a number >= 0 or a range (lo, hi) with 0 <= lo <= hi, got {v!r}")
        if self.depth_hole_prob >= 1:
            raise ValueError(f"RobotGap.depth_hole_prob must be < 1, got {self.depth_hole_prob}")

    @classmethod
    def none(cls) -> RobotGap:
        return cls((0.0, 0.0), (0.0, 0.0), (0.0, 0.0), (1.0, 1.0), (0, 0), 0.0, 0.0, 0.0, 0.0, 0.0)

    @classmethod
    def coerce(cls, value) -> RobotGap:
        if value is None or value is True:
            return cls()
        if value is False:
            return cls.none()
        if isinstance(value, cls):
            return value
        if isinstance(value, dict):
            return config_from_dict(cls, value, "robot_gap")
        raise TypeError(f"robot_gap must be a bool, a dict or RobotGap, got {type(value).__name__}")

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class ObjectGap:
    """Proxy-real's per-episode scales of the objects' physics (friction of every object, masses
    of the free objects, damping and friction of the articulated objects' joints)."""

    friction_scale: tuple[float, float] = (0.8, 1.2)
    mass_scale: tuple[float, float] = (0.8, 1.2)
    joint_damping_scale: tuple[float, float] = (0.7, 1.3)
    joint_friction_scale: tuple[float, float] = (0.5, 1.5)

    def as_dict(self) -> dict:
        return asdict(self)

"""Pointing priors: a VLM's answer to "where is this step's keypoint in this image?", a pixel.

A method asks ``prior.pixel(step, view, env_index) -> uv`` with its own view of the task camera
and lifts the pixel itself (:func:`roboseek_ms.perception.priors.lift`) with its own depth and
calibration. Two providers:

- :class:`OraclePointer`: a stand-in for a VLM. It sees the true image: the step's ground-truth
  keypoint (through a ``truth`` callback that the harness or the sim world owns, never the
  method) projected with the *true* camera, plus Gaussian pixel noise (``pixel_noise`` px per
  axis), and with probability ``wrong_part_prob`` another part of the object (``distractors``).
  Default error model: 4 px (about 1.2 % of a 320 px wide image) and 10 % wrong parts. These are
  our assumptions: we found no published per-pixel error for Embodied-R1 or RoboPoint (their
  papers report the share of points that land inside a target region); the sweep in
  ``bench/boundary.py`` shows what larger errors cost.
- :class:`FilePointer`: answers read from a JSON file, one per step (Embodied-R1's
  ``"<point>[[x, y]]</point>"``, pixels, or its 0..1000 scale): ``{"scale": 1000, "grasp_handle":
  "<point>[[512, 300]]</point>", ...}``. Checked when read (unknown steps, off-image points,
  missing depth under the point), every error naming the file, the step and the value.
"""

from __future__ import annotations

from typing import Callable, Protocol, Sequence

import numpy as np

from roboseek_ms.perception.camera import CameraView, PerceptionError, lift, pixel_index
from roboseek_ms.perception.priors import FileProvider, NoisyOracle


class Pointer(Protocol):
    def pixel(self, step, view: CameraView, env_index: int = 0) -> np.ndarray:
        """The answer for ``step``'s keypoint in ``view``: (u, v) pixels."""
        ...


class OraclePointer:
    """The VLM stand-in (module docstring). ``truth(step, env_index) -> world point [3]`` and
    ``true_views() -> [CameraView]`` are the harness's; ``distractors(step, env_index) -> [P, 3]``
    (optional) gives other parts of the object."""

    def __init__(self, truth: Callable, true_views: Callable, pixel_noise: float = 4.0, wrong_part_prob: float = 0.1,
                 distractors: Callable | None = None, seed: int = 0):
        if pixel_noise < 0 or not 0 <= wrong_part_prob <= 1:
            raise PerceptionError(f"OraclePointer: pixel_noise must be >= 0 and wrong_part_prob in [0, 1], got "
                                  f"{pixel_noise!r}, {wrong_part_prob!r}")
        self._truth, self._views, self._distractors = truth, true_views, distractors
        self.pixel_noise, self.wrong_part_prob = float(pixel_noise), float(wrong_part_prob)
        self.seed = int(seed)
        self._calls = 0
        self.last_wrong: bool = False

    def error_model(self) -> dict:
        return {"kind": "oracle", "pixel_noise_px": self.pixel_noise, "wrong_part_prob": self.wrong_part_prob}

    def pixel(self, step, view: CameraView, env_index: int = 0) -> np.ndarray:
        true = self._views()[env_index]
        name = step.keypoint
        d = self._distractors(step, env_index) if self._distractors is not None else []
        oracle = NoisyOracle({name: self._truth(step, env_index)}, pixel_noise=self.pixel_noise, depth_noise=0.0,
                             wrong_part_prob=self.wrong_part_prob, distractors={name: d} if len(d) else None,
                             seed=self.seed * 7919 + self._calls)
        self._calls += 1
        prop = oracle.propose(true, [name])[0]
        self.last_wrong = prop.wrong_part
        return np.asarray(prop.uv, dtype=float)


class FilePointer:
    """Answers per step from a JSON file (module docstring)."""

    def __init__(self, path, step_names: Sequence[str]):
        self._file = FileProvider(path)
        self.path = self._file.path
        unknown = sorted(set(self._file.points) - set(step_names))
        if unknown:
            raise PerceptionError(f"{self.path}: answers for unknown step(s) {unknown}; the task's steps: {list(step_names)}")
        self.steps = sorted(self._file.points)

    def error_model(self) -> dict:
        return {"kind": "file", "path": str(self.path), "steps": self.steps}

    def pixel(self, step, view: CameraView, env_index: int = 0) -> np.ndarray:
        if step.name not in self._file.points:
            raise PerceptionError(f"{self.path}: no answer for step {step.name!r}; the file answers {self.steps}")
        uv = self._file.pixel(step.name, view)
        try:
            i, j = pixel_index(uv, view)
        except PerceptionError as e:
            raise PerceptionError(f"{self.path}: step {step.name!r}: point {uv.tolist()} {e}") from None
        try:
            lift(uv, view)
        except PerceptionError as e:
            raise PerceptionError(f"{self.path}: step {step.name!r}: point {uv.tolist()}: {e}") from None
        return uv

"""Methods as plug-ins (DESIGN.md, "The boundary: what a method may see").

A method is a class with a ``name`` and two calls:

- ``prepare(env_id, robot)``: whatever it does offline, in the sim world (CEM, training), from
  files it was given; called once before the trials;
- ``run_trial(robot, steps, pointer, hooks) -> dict``: one trial from the robot's view
  (:class:`~roboseek_ms.execute.robot.RobotView`) only, with the task's step table (names,
  gripper modes, keypoint names: the task description) and the pointing prior (the VLM's
  answers on the camera image). ``hooks`` are the harness's ``before_step(step)`` and
  ``after_step(step, outcome)``: the judge scores each step as it ends; the method calls them and
  learns nothing from them.

Methods are found through the packaging entry-point group ``roboseek_ms.methods`` (``pyproject.toml``),
so that the top-level ``baselines`` package plugs in and this package never imports it.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from importlib.metadata import entry_points
from pathlib import Path
from typing import Protocol, Sequence

from roboseek_ms.execute.episode import KeypointSource, execute_task
from roboseek_ms.execute.reachers import load_reacher
from roboseek_ms.execute.robot import RobotView
from roboseek_ms.keypoints.attention_file import read_attention, read_attention_actuators, read_attention_packages
from roboseek_ms.perception.registration import PackageModel
from roboseek_ms.tasks.registry import task_class
from roboseek_ms.tasks.steps import TaskStep

GROUP = "roboseek_ms.methods"


@dataclass
class TrialHooks:
    before_step: object = None
    after_step: object = None


class Method(Protocol):
    name: str

    def prepare(self, env_id: str, robot: str, step_names: Sequence[str]) -> dict: ...

    def run_trial(self, robot: RobotView, steps: Sequence[TaskStep], pointer, hooks: TrialHooks) -> dict: ...


FROM_ATTENTION = "attention"
"""The roboseek method's default reacher: what the attention file was refined with (below)."""


def resolve_reacher(kind: str, attention: Path | None) -> str:
    """``kind`` where it names a reacher; ``"attention"``: ``actuator`` where the attention file
    names per-step actuators (``roboseek pipeline --reacher actuator`` trained them and CEM rolled
    them out), else ``ik`` (what the pipeline's default ran)."""
    if kind != FROM_ATTENTION:
        return kind
    return "actuator" if read_attention_actuators(attention) else "ik"


def nominal_offsets(steps: Sequence[TaskStep]) -> dict:
    return {s.name: s.offset for s in steps if s.offset is not None}


class RoboSeekMethod:
    """RoboSeek at trial time: each perceived step's keypoint from the pointing prior on this
    trial's image, lifted with the robot's depth, then (``registration``, where the attention file
    names the reconstructed packages) read off the package registered into the trial's point
    cloud, moved by the step's CEM residual; each derived
    step's keypoint from CEM's refined offset (or the task's nominal where the attention file has
    none); the executor driven by ``reacher`` (by default the attention file's: its per-step
    actuators where it names them, else IK; :func:`resolve_reacher`). Offline (``roboseek pipeline``) it writes the
    attention file this reads."""

    name = "roboseek"

    def __init__(self, attention: Path | None = None, reacher: str = FROM_ATTENTION, checkpoint: Path | None = None,
                 registration: bool = True, visibility: bool = True, **_):
        self.attention, self.reacher_kind, self.checkpoint = attention, reacher, checkpoint
        self.registration, self.visibility = registration, visibility
        self.residuals: dict = {}
        self.offsets: dict = {}
        self.models: dict = {}
        self.aliases: dict = {}
        self.step_actuators: dict = {}

    def prepare(self, env_id: str, robot: str, step_names: Sequence[str]) -> dict:
        self.residuals, self.offsets = read_attention(self.attention, list(step_names))
        self.reacher_kind = resolve_reacher(self.reacher_kind, self.attention)
        self.step_actuators = read_attention_actuators(self.attention) if self.reacher_kind != "ik" else {}
        unknown = sorted(set(self.step_actuators) - set(step_names))
        if unknown:
            raise KeyError(f"{self.attention}: field 'actuators': unknown step(s) {unknown}; valid steps: {list(step_names)}")
        packages = read_attention_packages(self.attention) if self.registration else None
        cls = task_class(env_id)
        self.aliases = cls.KEYPOINT_ALIASES
        self.models = {} if packages is None else {
            c: PackageModel.from_package(Path(packages) / c, derived=partial(cls.package_keypoints, c))
            for c in cls.SPEC.objects if (Path(packages) / c).exists()}
        return {"attention": str(self.attention) if self.attention else None, "residuals": self.residuals,
                "offsets": {k: list(map(list, v)) for k, v in self.offsets.items()}, "reacher": self.reacher_kind,
                "registration": sorted(self.models) or None, "packages": packages,
                "visibility": self.visibility if self.models else None,
                "step_actuators": dict(self.step_actuators) or None}

    def run_trial(self, robot: RobotView, steps: Sequence[TaskStep], pointer, hooks: TrialHooks) -> dict:
        reacher = load_reacher(robot.facts, self.reacher_kind, self.checkpoint, step_checkpoints=self.step_actuators)
        source = KeypointSource(pointer, dict(self.residuals), {**nominal_offsets(steps), **self.offsets},
                                self.models, self.aliases, visibility=self.visibility)
        out = execute_task(robot, steps, source, reacher, after_step=hooks.after_step, before_step=hooks.before_step)
        return {"steps": out["steps"], "perceived": source.perceived}


def method_names() -> list[str]:
    return sorted({ep.name for ep in entry_points(group=GROUP)} | {"roboseek"})


def load_method(name: str, **kwargs):
    """The method ``name`` from the entry points (``roboseek`` is built in)."""
    if name == "roboseek":
        return RoboSeekMethod(**kwargs)
    found = [ep for ep in entry_points(group=GROUP) if ep.name == name]
    if not found:
        raise ValueError(f"--method: unknown method {name!r}; valid: {method_names()} (methods plug in through the "
                         f"{GROUP!r} entry-point group)")
    return found[0].load()(**kwargs)

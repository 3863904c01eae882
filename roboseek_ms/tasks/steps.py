"""Task steps: the unit a long-horizon task is made of (DESIGN.md, "Task step").

A step names the asset it acts on, the semantic keypoint of that asset's package (or a target
derived from it, such as "where the handle is when the drawer is open"), a gripper mode, a
task-completion reward and a success predicate over batched tensors, and a budget of control
steps. CEM centres its prior on :func:`step_keypoint_pose`; the executor drives the TCP there.

Envs that expose steps implement ``task_steps`` (a tuple of :class:`TaskStep`) and
``keypoint_pose(object, keypoint) -> (pos [N, 3], quat [N, 4])``; :class:`StepsMixin` gives
``step_by_name`` and ``step_names``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

GRIPPER_MODES = ("open_then_close", "closed", "release")


@dataclass(frozen=True)
class TaskStep:
    name: str
    object: str
    """Which asset of the scene the step acts on (a key of the env's ``objects``)."""
    keypoint: str
    """A semantic keypoint of that asset's package, or a target the env derives from one."""
    gripper: str
    """``open_then_close``: open until the keypoint is reached, then close; ``closed``: closed
    throughout (pushing, or carrying what is already held); ``release``: open at the end."""
    reward: Callable[[object], torch.Tensor]
    """env -> [num_envs] float, a pure task-completion reward."""
    success: Callable[[object], torch.Tensor]
    """env -> [num_envs] bool."""
    budget: int = 60
    """Control steps (20 Hz) the step may take."""
    motion: Callable | None = None
    """``(env, pos [N, 3], quat [N, 4]) -> [Waypoint]``: how the TCP moves to act at the keypoint,
    when the gripper mode's default (:func:`roboseek_ms.execute.executor.step_motion`) does not fit."""

    def __post_init__(self):
        if self.gripper not in GRIPPER_MODES:
            raise ValueError(f"step {self.name!r}: gripper {self.gripper!r}; valid: {list(GRIPPER_MODES)}")
        if self.budget <= 0:
            raise ValueError(f"step {self.name!r}: budget must be > 0, got {self.budget}")


class StepsMixin:
    """``step_by_name`` / ``step_names`` over an env's ``task_steps``."""

    task_steps: tuple[TaskStep, ...] = ()

    @property
    def step_names(self) -> list[str]:
        return [s.name for s in self.task_steps]

    def step_by_name(self, name: str) -> TaskStep:
        for s in self.task_steps:
            if s.name == name:
                return s
        raise KeyError(f"unknown step {name!r}; valid steps: {self.step_names}")


def step_keypoint_pose(env, step: TaskStep | str) -> tuple[torch.Tensor, torch.Tensor]:
    """The current world pose of ``step``'s keypoint: (pos [N, 3], quat [N, 4] wxyz)."""
    env = getattr(env, "unwrapped", env)
    if isinstance(step, str):
        step = env.step_by_name(step)
    return env.keypoint_pose(step.object, step.keypoint)

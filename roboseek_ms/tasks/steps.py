"""Task steps: the unit a long-horizon task is made of (DESIGN.md, "Task step").

A step names the asset it acts on and the semantic keypoint of that asset's package, a gripper
mode, a task-completion reward and a success predicate over batched tensors (both read the
simulator's state: the reward serves CEM and training in the sim world, the predicate the judge),
and a budget of control steps.

Where the step's keypoint comes from when a method runs it:

- ``frame is None``: *perceived* on the task camera's image (a prior's 2-D point lifted with
  depth), with its orientation from the local geometry of the point cloud (``orient``);
- ``frame = "<earlier step>"``: *derived* from what the robot did: a pose offset in the frame of
  the TCP pose where that earlier step ended (by the robot's own forward kinematics). Where the
  handle ended up after the pull, say, is where the robot's hand ended up, not a reading of the
  drawer's joint. The offset is the method's to find (CEM refines it in the sim world).

The env's own pose of the step's keypoint (:func:`step_keypoint_pose`) is ground truth: the judge,
the VLM stand-in's answers and the sim world's rewards may read it, a method in proxy-real may not.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

GRIPPER_MODES = ("open_then_close", "closed", "release")
ORIENT_RULES = ("front", "front_across", "top_down_across", "down", "side")
"""How a perceived keypoint's orientation follows from the point cloud around it
(:mod:`roboseek_ms.perception.geometry`): ``front`` (approach against the surface normal, the TCP's
y up: a handle on a front), ``front_across`` (the same approach, the fingers closing level: a
vertical bar, an upright object from its face), ``top_down_across`` (the TCP pointing down, the fingers closing across
the object's long axis), ``down`` (pointing down, no yaw), ``side`` (approach level from the robot's
base toward the point, the fingers closing level across it: a cup from its side)."""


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
    """env -> [num_envs] float, a task-completion reward over the simulator's state (never a
    distance to a keypoint the env knows)."""
    success: Callable[[object], torch.Tensor]
    """env -> [num_envs] bool: the judge's predicate. It never ends a step."""
    budget: int = 60
    """Control steps (20 Hz) the step may take."""
    motion: Callable | None = None
    """``(pos [N, 3], quat [N, 4], memory) -> [Waypoint]``: how the TCP moves to act at the keypoint,
    when the gripper mode's default (:func:`roboseek_ms.tasks.motion.step_motion`) does not fit.
    ``memory`` holds the episode's earlier steps' records (the robot's own)."""
    frame: str | None = None
    """None: the keypoint is perceived; else the earlier step in whose end TCP frame it is derived."""
    orient: str = "down"
    """For a perceived keypoint: how its orientation follows from the point cloud (ORIENT_RULES)."""
    transition: Callable | None = None
    """``transition(previous, tcp_p, tcp_q, pos, quat, memory) -> [Waypoint]``: the step's own safe
    move from the step before, when :func:`roboseek_ms.tasks.motion.transition`'s default (let
    go, back off along the approach, rise, turn) does not fit the scene."""
    tilt: float = 0.0
    """For a perceived ``front`` / ``front_across`` keypoint: rad its approach is pitched down from the horizontal,
    the robot's reach (a layout's reach search), not the object's."""
    offset: tuple | None = None
    """For a derived keypoint: the task's nominal ((x, y, z) m, (w, x, y, z)) in ``frame``'s end TCP
    frame, what a method starts from (the task designer's plan: "pull 15 cm back")."""
    doc: str = ""
    """What completing the step means, in words (the prompt of :mod:`roboseek_ms.rewardgen`)."""
    tool: tuple[str, str] | None = None
    """``(object, keypoint)`` of a held tool whose point acts at the step's keypoint (a cup's lip
    over a bowl): the executor measures that point in the TCP frame once the grasp of ``object``
    has closed (:attr:`roboseek_ms.execute.runner.StepRecord.tool_offset`), and the step's
    ``motion`` moves the TCP so that the tool point goes where the step wants it."""

    def __post_init__(self):
        if self.gripper not in GRIPPER_MODES:
            raise ValueError(f"step {self.name!r}: gripper {self.gripper!r}; valid: {list(GRIPPER_MODES)}")
        if self.budget <= 0:
            raise ValueError(f"step {self.name!r}: budget must be > 0, got {self.budget}")
        if self.frame is not None and self.offset is None:
            raise ValueError(f"step {self.name!r}: a derived step (frame {self.frame!r}) needs a nominal offset")
        if self.tool is not None and (len(self.tool) != 2 or not all(isinstance(x, str) for x in self.tool)):
            raise ValueError(f"step {self.name!r}: tool must be (object, keypoint), got {self.tool!r}")
        if self.orient not in ORIENT_RULES:
            raise ValueError(f"step {self.name!r}: orient {self.orient!r}; valid: {list(ORIENT_RULES)}")

    @property
    def perceived(self) -> bool:
        return self.frame is None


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
    """The ground-truth world pose of ``step``'s keypoint now: (pos [N, 3], quat [N, 4] wxyz).
    For the judge, the VLM stand-in and the sim world; never handed to a method in proxy-real."""
    env = getattr(env, "unwrapped", env)
    if isinstance(step, str):
        step = env.step_by_name(step)
    return env.keypoint_pose(step.object, step.keypoint)

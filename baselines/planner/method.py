"""The paper's "Embodied-R1 + motion planner" baseline, under the same boundary as RoboSeek.

Each perceived step's keypoint is the pointing prior's pixel on the trial's task camera (the same
prior, error model and seeds as ``roboseek``), lifted with the robot's own depth, its orientation
from the local point cloud; each derived step takes the task's nominal offset. No CEM, no learned
actuator: a planner drives the TCP through the step's waypoints. The planner is the project's
straight-line IK planner (``execute.reachers.IKReacher`` on ``tasks.motion``'s waypoints): mplib,
ManiSkill's planner, crashes under numpy 2.4 in this environment and rejects our capsule collision
shapes (DESIGN.md, "Machines"), so it is not used; collision geometry comes from nothing here
beyond the motion's level-then-down free-space paths.
"""

from __future__ import annotations

from typing import Sequence

from roboseek_ms.eval.methods import RoboSeekMethod, TrialHooks
from roboseek_ms.execute.robot import RobotView
from roboseek_ms.tasks.steps import TaskStep


class PlannerMethod:
    name = "planner"

    def __init__(self, **_):
        self._inner = RoboSeekMethod(attention=None, reacher="ik")

    def prepare(self, env_id: str, robot: str, step_names: Sequence[str]) -> dict:
        self._inner.prepare(env_id, robot, step_names)
        return {"planner": "straight-line IK (mplib unusable under numpy 2.4)", "refinement": None}

    def run_trial(self, robot: RobotView, steps: Sequence[TaskStep], pointer, hooks: TrialHooks) -> dict:
        return self._inner.run_trial(robot, steps, pointer, hooks)

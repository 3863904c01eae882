"""CEM's objective for one step of a task, in the sim world (Algorithm 1 with physics rollouts).

The step's start state: the env reset with ``seed``, the steps before it run by the executor
through the robot's view (their keypoints from the keypoint source as refined so far), then the
env's state dict (the task base's includes the step index, controller targets and actions in
flight) and the episode memory. Each candidate (a keypoint position [3]) is rolled out from that
state: the step's motion to it, ending on what the robot senses. Its return is the step's
task-completion reward when the step ends (the sim world's state: the drawer's opening, the banana
held (after a small tug: :func:`hold_test`) or in the tray, never the distance to a keypoint the
env knows), less ``reach_gap_weight``
times the reach gap on grasp steps: how far the TCP stayed from the candidate, and how far the
grasped object was shoved as the fingers closed (measured in the sim's state). The task reward
alone is nearly flat over candidates that still end in a grasp: the closing fingers centre the
hand on a handle up to about 2 cm off.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from roboseek_ms.execute.episode import execute_task
from roboseek_ms.execute.robot import robot_view
from roboseek_ms.execute.runner import run_step, run_waypoints
from roboseek_ms.tasks.motion import CLOSED, Waypoint, approach_axis
from roboseek_ms.tasks.steps import TaskStep, step_keypoint_pose


def _clone(v):
    if isinstance(v, dict):
        return {k: _clone(x) for k, x in v.items()}
    return v.clone() if isinstance(v, torch.Tensor) else v


@dataclass
class StepStart:
    """A step's start state, to restart its rollouts from (picklable: sent to rollout workers)."""

    step_name: str
    previous: str | None
    seed: int
    state: dict
    memory: dict
    keypoint_quat: torch.Tensor
    before: list

    def restore(self, env) -> None:
        env.unwrapped.set_state_dict(_clone(self.state))


def prepare_step_start(env, step_name: str, seed: int, reacher, keypoints, keypoint_quat=None) -> StepStart:
    """Reset with ``seed``, run the steps before ``step_name`` and save the state.
    ``keypoint_quat(robot, step, memory)`` gives the candidates' orientation (default: the
    keypoint source's own)."""
    u = env.unwrapped
    step = u.step_by_name(step_name)  # KeyError with the valid names
    env.reset(seed=seed)
    i = u.step_names.index(step.name)
    robot = robot_view(env, seed)
    done = execute_task(robot, u.task_steps[:i], keypoints, reacher)
    memory = done["memory"]
    _, quat = keypoints(robot, step, memory)
    before = [{"name": o.name, "success": bool(u.step_by_name(o.name).success(u)[0])} for o in done["steps"]]
    return StepStart(step.name, u.task_steps[i - 1].name if i else None, seed, _clone(u.get_state_dict()),
                     memory, quat.cpu().float(), before)


def restore_step_start(env, start: StepStart) -> None:
    """Another process's :class:`StepStart` in this env: reset with its seed (what a reset sets
    outside the state), then its state. Re-running the earlier steps instead would not do: after
    a grasp the physics of two processes had drifted apart (PhysX's solver caches lie outside the
    state dict; measured: a state difference of 11.9 at place_banana's start)."""
    env.reset(seed=start.seed)
    start.restore(env)


HOLD_TEST = 0.03
"""m the TCP moves back along its approach axis, fingers closed, after a grasp closes in CEM's
rollouts: a grasp that holds only until the object is moved (a banana pinched at its tip) then
loses the step's ``grasped`` reward. The executor itself does not tug."""


def hold_test(robot, reacher, distance: float = HOLD_TEST, steps: int = 15) -> None:
    p, q = robot.tcp_pose()
    back = Waypoint(p - distance * approach_axis(q), q, CLOSED, 0.01, steps)
    run_waypoints(robot, [back], reacher, torch.ones(robot.num_envs, dtype=torch.bool), budget=steps)


def rollout_candidates(env, start: StepStart, reacher, rows: torch.Tensor, ids: list[int], qpos_noise: float,
                       seed: int, at_end=None) -> list[tuple[float, bool, float]]:
    """Each row [3] (a keypoint position) rolled out from ``start``: (reward, success, reach gap).
    Rollout ``ids[i]`` draws its qpos noise from its own stream, wherever it runs. ``at_end(env)``
    is told where each rollout's step ends (to record the state its reward reads)."""
    u = env.unwrapped
    step: TaskStep = u.step_by_name(start.step_name)
    previous = u.step_by_name(start.previous) if start.previous else None
    grasp = step.gripper == "open_then_close"
    if hasattr(reacher, "set_step"):  # one actuator per step
        reacher.set_step(step)
    out = []
    for row, i in zip(rows, ids):
        start.restore(env)
        if qpos_noise > 0:
            g = torch.Generator().manual_seed(seed * 1_000_003 + int(i))
            q = u.agent.robot.get_qpos().clone()
            n = len(u.agent.arm_joint_names)
            q[:, :n] += torch.randn(q.shape[0], n, generator=g).to(q.device) * qpos_noise
            u.agent.robot.set_qpos(q)
        held_from = step_keypoint_pose(u, step)[0].clone() if grasp else None
        memory = {k: v for k, v in start.memory.items()}
        robot = robot_view(env, start.seed)
        o, _ = run_step(robot, step, row[None].float(), start.keypoint_quat, reacher, previous, memory)
        gap = float(o.reach_gap[0])
        if grasp:  # still held after a small tug back along the approach (up, for a top grasp)
            hold_test(robot, reacher)
        if grasp:  # how far the object was shoved: a keypoint off a banana gets it pushed into the hand
            gap = max(gap, float(torch.linalg.norm(step_keypoint_pose(u, step)[0] - held_from, dim=-1)[0]))
        if at_end is not None:
            at_end(u)
        out.append((float(step.reward(u)[0]), bool(step.success(u)[0]), gap))
    return out

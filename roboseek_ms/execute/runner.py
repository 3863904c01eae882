"""Running a step (DESIGN.md, "Execution"): a task step's motion driven by a reacher at 20 Hz, on
the robot's own sensors only (:class:`~roboseek_ms.execute.robot.RobotView`).

A step ends on what the robot senses, never on a predicate of the simulator: the TCP arrived at
its last waypoint (its own FK), the fingers stopped closing before they closed fully (something
is held: a grasp ends there), the motion's planned length done, or the step's budget of control
steps spent. Between steps the executor backs away safely (:func:`roboseek_ms.tasks.motion.transition`).
Everything runs batched: each env follows its own waypoints; an env whose step is over holds
still. What each step did goes into the episode's memory as a :class:`StepRecord`, from which
later steps derive their keypoints (:mod:`roboseek_ms.tasks.steps`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

from roboseek_ms.execute.robot import RobotView
from roboseek_ms.tasks.motion import OPEN, STALL_GAIN, Waypoint, free_space_path, step_motion, transition
from roboseek_ms.tasks.steps import TaskStep
from roboseek_ms.utils.geometry import quat_angle, quat_to_matrix

HELD_OPENING = 0.003
"""m the finger stops short of fully closed (its joint's lower limit): more than this, something is held."""
STOPPED = 2e-4
"""m per control step: the fingers moved less than this, they have stopped."""


@dataclass
class StepRecord:
    """What a step did, as the robot knows it: the keypoint it acted at, where its TCP ended (own
    FK), and whether the fingers hold something at the end."""

    name: str
    keypoint_pos: torch.Tensor
    keypoint_quat: torch.Tensor
    tcp_pos: torch.Tensor
    tcp_quat: torch.Tensor
    held: torch.Tensor
    hold_offset: torch.Tensor | None = None
    """[N, 3] in the TCP frame: where the TCP holds the object relative to the object's own
    reference point (a perceived keypoint's refinement residual; carried on while the object stays
    held). Later steps derive their keypoints from :meth:`frame` so that a residual learned for one
    grasp (along a handle's bar, say) does not shift them."""
    tool_offset: torch.Tensor | None = None
    """[N, 3] in the TCP frame where the step ended: the point of the held tool that a later step
    acts with (its ``tool``), measured once the grasp closed; None where no later step asks."""

    def frame(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The object's reference frame where the step ended: the TCP pose less the hold offset."""
        if self.hold_offset is None:
            return self.tcp_pos, self.tcp_quat
        return self.tcp_pos - (quat_to_matrix(self.tcp_quat) @ self.hold_offset[..., None])[..., 0], self.tcp_quat


@dataclass
class StepOutcome:
    name: str
    steps: list[int]
    keypoint_pos: list[list[float]]
    held: list[bool]
    """The fingers stopped on something when the step ended (the robot's own reading)."""
    actuator_fraction: float | None = None
    """The share of the step's control steps (its transition in, its free-space move and its
    motion) the learned actuator drove; None for a reacher that does not say."""
    reach_gap: list[float] | None = None
    """Per env, metres: how far the TCP (own FK) stayed from the step's keypoint: the closest it
    came during the motion; for a grasp at least where it ended once the fingers closed."""


def run_waypoints(robot: RobotView, waypoints: list[Waypoint], reacher, active: torch.Tensor, budget: int,
                  on_step: Callable | None = None) -> dict:
    """Drive every active env through ``waypoints``; an env stops at its last waypoint, when a
    grasp hold finds the fingers stopped on something, or after ``budget`` control steps. A
    waypoint with ``stall`` also ends where the TCP stops gaining on it (blocked).
    Returns per-env ``steps``, ``held`` and ``actuator_steps``."""
    n = robot.num_envs
    seg = torch.zeros(n, dtype=torch.long)
    in_seg = torch.zeros(n, dtype=torch.long)
    steps = torch.zeros(n, dtype=torch.long)
    running = active.clone().cpu()
    used_actuator = torch.zeros(n)
    held = torch.zeros(n, dtype=torch.bool)
    if not waypoints:
        return {"steps": steps, "held": held, "actuator_steps": used_actuator}
    reacher.reset()
    hold_grip = torch.full((n,), OPEN)
    anchor = torch.zeros(n, 3)  # per env: the TCP where its current relative waypoint began
    last = len(waypoints) - 1
    closed = robot.facts.gripper_min
    grip_prev = robot.gripper_opening().cpu()
    closing = torch.zeros(n, dtype=torch.bool)  # the fingers have begun to move in this hold
    best = torch.full((n,), float("inf"))  # a stalling waypoint: the closest the TCP came to it ...
    since = torch.zeros(n, dtype=torch.long)  # ... and the control steps since it last gained STALL_GAIN
    while running.any():
        idx = seg.clamp(max=last)
        starting = (in_seg == 0) & running
        tcp_p, tcp_q = robot.tcp_pose()
        if starting.any() and any(waypoints[int(idx[e])].relative for e in torch.nonzero(starting)[:, 0].tolist()):
            for e in torch.nonzero(starting)[:, 0].tolist():
                if waypoints[int(idx[e])].relative:
                    anchor[e] = tcp_p[e]
        pos = torch.stack([waypoints[int(i)].pos[e].cpu() + (anchor[e] if waypoints[int(i)].relative else 0.0)
                           for e, i in enumerate(idx.tolist())])
        quat = torch.stack([waypoints[int(i)].quat[e].cpu() for e, i in enumerate(idx.tolist())])
        grip = torch.tensor([waypoints[int(i)].gripper for i in idx.tolist()])
        via_now = torch.tensor([waypoints[int(i)].via for i in idx.tolist()])
        if hasattr(reacher, "set_via"):
            reacher.set_via(via_now)
        arm = reacher.arm_action(robot, pos, quat).cpu().float()
        unreachable = getattr(reacher, "unreachable", None)
        skip = torch.zeros(n, dtype=torch.bool)
        if unreachable is not None:
            skip = via_now & unreachable.cpu() & running
        used = getattr(reacher, "last_used", None)
        if used is not None:
            used_actuator += (used.cpu() & running).float()
        hold_grip = torch.where(running, grip, hold_grip)
        arm = torch.where(running[:, None], arm, torch.zeros_like(arm))
        robot.command(arm, hold_grip)
        if on_step is not None:
            on_step()
        steps += running.long()
        in_seg += running.long()
        grip_now = robot.gripper_opening().cpu()
        tcp_p, tcp_q = robot.tcp_pose()
        reached = torch.zeros(n, dtype=torch.bool)
        for e in torch.nonzero(running)[:, 0].tolist():
            w = waypoints[int(idx[e])]
            if w.hold > 0:
                reached[e] = in_seg[e] >= w.hold
                moved = abs(float(grip_now[e] - grip_prev[e])) >= STOPPED
                if w.grasp and moved:
                    closing[e] = True  # (the command reaches the fingers only after the arm's latency)
                elif w.grasp and closing[e]:
                    # the fingers moved and have stopped: on something, or fully closed on nothing
                    held[e] = float(grip_now[e]) - closed > HELD_OPENING
                    reached[e] = True
                if w.grasp and reached[e]:
                    held[e] = float(grip_now[e]) - closed > HELD_OPENING
            else:
                d = float(torch.linalg.norm(tcp_p[e] - pos[e]))
                there = d <= w.tol
                turned = float(quat_angle(tcp_q[e], w.quat[e].cpu().to(tcp_q.dtype))) <= w.rot_tol
                blocked = False
                if w.stall > 0:
                    if in_seg[e] == 1 or d < best[e] - STALL_GAIN:
                        best[e], since[e] = d, 0
                    else:
                        since[e] += 1
                    blocked = bool(since[e] >= w.stall)
                reached[e] = (there and turned) or in_seg[e] >= w.max_steps or bool(skip[e]) or blocked
        grip_prev = grip_now
        closing &= ~reached
        seg = torch.where(reached & running, seg + 1, seg)
        in_seg = torch.where(reached, torch.zeros_like(in_seg), in_seg)
        running &= (seg <= last) & (steps < budget)
    return {"steps": steps, "held": held, "actuator_steps": used_actuator}


def run_step(robot: RobotView, step: TaskStep, pos: torch.Tensor, quat: torch.Tensor, reacher,
             previous: TaskStep | None = None, memory: dict | None = None,
             active: torch.Tensor | None = None) -> tuple[StepOutcome, StepRecord]:
    """One step: the safe transition from ``previous``, then the step's motion to the keypoint
    (pos [N, 3], quat [N, 4], world), ending on what the robot senses (module docstring)."""
    n = robot.num_envs
    memory = memory if memory is not None else {}
    pos, quat = pos.cpu().float(), quat.cpu().float()
    active = torch.ones(n, dtype=torch.bool) if active is None else active.cpu().bool()
    tcp_p, tcp_q = robot.tcp_pose()
    pre = transition(previous, step, tcp_p, tcp_q, pos, quat, memory)
    driven, total = 0.0, 0.0  # control steps the actuator drove, all control steps

    def count(r: dict) -> None:
        nonlocal driven, total
        driven += float(r["actuator_steps"].sum())
        total += float(r["steps"].sum())

    if pre:
        count(run_waypoints(robot, pre, reacher, active, budget=sum(w.hold or w.max_steps for w in pre)))
    motion = step_motion(step, pos, quat, memory)
    # between steps, through the free space to the first waypoint along lines rather than the
    # reacher's own path (from the rest pose, where a task starts, the direct path is clear)
    if previous is not None:
        tcp_p, tcp_q = robot.tcp_pose()
        go = free_space_path(tcp_p, tcp_q, motion[0])
        if go:
            count(run_waypoints(robot, go, reacher, active, budget=sum(w.max_steps for w in go)))

    def miss() -> torch.Tensor:
        return torch.linalg.norm(robot.tcp_pose()[0] - pos, dim=-1)

    gap = miss()
    r = run_waypoints(robot, motion, reacher, active, budget=step.budget,
                      on_step=lambda: torch.minimum(gap, miss(), out=gap))
    if step.gripper == "open_then_close":  # where the hand ended once the fingers closed
        gap = torch.maximum(gap, miss())
    count(r)
    frac = driven / max(total, 1.0) if hasattr(reacher, "last_used") else None
    held = r["held"] if step.gripper == "open_then_close" else (robot.gripper_opening().cpu() - robot.facts.gripper_min
                                                               > HELD_OPENING)
    tcp_p, tcp_q = robot.tcp_pose()
    record = StepRecord(step.name, pos, quat, tcp_p, tcp_q, held)
    memory[step.name] = record
    return StepOutcome(step.name, r["steps"].tolist(), pos.tolist(), held.tolist(), frac, gap.tolist()), record

"""A whole episode: a task's steps in order, each step's keypoint asked when it starts.

:class:`KeypointSource` is the method side of the boundary: it sees the robot's view only. A
perceived step's keypoint is the pointing prior's pixel on this trial's task camera image, lifted
with the robot's own (noisy) depth and (slightly wrong) calibration, its orientation from the
point cloud around it, moved by the step's residual (learned by CEM, in the keypoint's frame). A
registered reconstructed package, where one is given, says where the keypoint is on the whole object;
a fixture's registration (an articulated package, root fixed) carries to its later steps where their
own does not pass (:attr:`KeypointSource.fixtures`). A
derived step's keypoint is an offset in the frame where an earlier step's TCP ended
(:mod:`roboseek_ms.tasks.steps`).

:func:`execute_task` runs the steps; ``after_step(step, outcome)`` lets the harness judge each
step as it ends (it reads the env; the executor never does). Where a later step acts with a held
tool (``TaskStep.tool``), the tool's point is perceived once the grasp of the tool has closed
(:meth:`KeypointSource.tool_point`) and kept in the TCP frame (``StepRecord.tool_offset``).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable, Sequence

import numpy as np
import torch

from roboseek_ms.execute.robot import RobotView
from roboseek_ms.execute.runner import StepOutcome, run_step
from roboseek_ms.perception.camera import PerceptionFailure, lift
from roboseek_ms.perception.geometry import orientation, snap_to_object, view_points
from roboseek_ms.perception.registration import PackageModel, register
from roboseek_ms.tasks.steps import TaskStep
from roboseek_ms.utils.geometry import quat_mul, quat_to_matrix


@dataclass
class KeypointSource:
    """Keypoints from what the robot sees and did (module docstring). ``pointer``: the pointing
    prior (:mod:`roboseek_ms.perception.pointing`); ``residuals[step]``: position offsets [3] in the
    perceived keypoint's frame; ``offsets[step]``: (position [3], quat [4]) in the frame step's
    end TCP frame, for derived steps."""

    pointer: object | None = None
    residuals: dict[str, Sequence[float]] = field(default_factory=dict)
    offsets: dict[str, tuple[Sequence[float], Sequence[float]]] = field(default_factory=dict)
    models: dict[str, PackageModel] = field(default_factory=dict)
    """Reconstructed packages by object: a perceived keypoint is then read off the package
    registered into the view, seeded by the prior's point (:mod:`roboseek_ms.perception.registration`)."""
    aliases: dict[str, dict[str, tuple[str, ...]]] = field(default_factory=dict)
    """The task's names of its package keypoints (``KEYPOINT_ALIASES``)."""
    min_fitness: float = 0.25
    """A registration that explains less of the scene than this is not trusted: the prior's point
    stays. (A pass on the model's side of the match instead, its visible surface covered by depth
    points at 0.8 or more, let Drawer Pick-Out's banana in the open tray through at fitness 0.10-0.19
    and its keypoint then sat 49-197 mm off, against the prior point's 17-46 mm in 8 of the 10 trials; so
    ``Registration.coverage`` is reported in the rows, not checked.)"""
    table_z: float = 0.0
    """The table's height (m), the robot's knowledge of its workspace: a prior's point lifted onto
    the table next to an object is moved onto the object (:func:`~roboseek_ms.perception.geometry.snap_to_object`)."""
    max_surface_gap: float = 0.02
    """Nor one whose keypoint lies further than this (m) from every depth point: a keypoint on a
    handle or a banana's top is on the surface the camera sees."""
    self_filter: float = 0.06
    """Radius (m) of the spheres along the arm (its links' origins by its own FK, three more on
    each segment between them) whose depth points a registration leaves out: the hand that holds
    Barbecue's brush filled the crop around its bristles (fitness 0.06-0.20, none passed). 0: off."""
    visibility: bool = True
    """Registrations pair the view's points with the model's surface the camera could see
    (:func:`~roboseek_ms.perception.registration.visible_surface`). Off: with all of it, as before
    the sixteenth session, the residual weights and best-iteration rule kept
    (``bench/registration_error.py`` compares them)."""
    perceived: dict[str, list] = field(default_factory=dict)
    """Filled as the steps run: the pixel and the lifted point of each perceived step, per env."""
    fixtures: dict[tuple[str, int], tuple[np.ndarray, str]] = field(default_factory=dict)
    """(object, env) -> (pose [4, 4], step): the first registration of a fixture (an articulated
    package, its root fixed in the scene) that passed the checks, and the step it was made at. A
    later step on a keypoint of the fixture's root link whose own registration does not pass
    reads its keypoint off this one: the oven's ``inside`` is hidden behind the arm and the bread
    at place_bread, while grasp_handle saw the closed oven whole."""

    def __call__(self, robot: RobotView, step: TaskStep, memory: dict) -> tuple[torch.Tensor, torch.Tensor]:
        if step.perceived:
            return self._perceive(robot, step)
        if step.frame not in memory:
            raise KeyError(f"step {step.name!r} is derived in the frame of {step.frame!r}, which has not run")
        if step.name not in self.offsets:
            raise KeyError(f"step {step.name!r}: no offset in {step.frame!r}'s frame (the attention file's "
                           f"'offset' of the step, or the task's nominal one)")
        fp, fq = memory[step.frame].frame()
        off_p, off_q = self.offsets[step.name]
        off_p = torch.as_tensor(off_p, dtype=torch.float32).reshape(1, 3, 1)
        off_q = torch.as_tensor(off_q, dtype=torch.float32).reshape(1, 4).expand(fq.shape[0], 4)
        pos = fp + (quat_to_matrix(fq) @ off_p)[..., 0]
        quat = quat_mul(fq, off_q)
        hold = self._held_offset(step, memory)
        if hold is not None:  # the hand still holds the object where it grasped it: its TCP goes there
            pos = pos + (quat_to_matrix(quat) @ hold[..., None])[..., 0]
        return pos, quat

    @staticmethod
    def _held_offset(step: TaskStep, memory: dict) -> torch.Tensor | None:
        """A derived step right after its frame step, fingers still closed on what that step held,
        keeps that step's hold offset; any other step holds nothing of an earlier step."""
        if step.perceived or step.gripper != "closed" or not memory or list(memory)[-1] != step.frame:
            return None
        rec = memory[step.frame]
        return rec.hold_offset if bool(rec.held.all()) else None

    def hold_offset(self, step: TaskStep, memory: dict) -> torch.Tensor | None:
        """Where the TCP holds ``step``'s object relative to its reference point once the step is
        done (:class:`~roboseek_ms.execute.runner.StepRecord`): a perceived grasp's residual; a step
        that keeps holding what its frame step held carries that step's offset; else none. Called
        after the step ran, with the memory holding it."""
        if step.perceived and step.gripper == "open_then_close" and step.name in self.residuals:
            return torch.as_tensor(self.residuals[step.name], dtype=torch.float32).reshape(1, 3)
        before = {k: v for k, v in memory.items() if k != step.name}
        return self._held_offset(step, before)

    def tool_point(self, robot: RobotView, step: TaskStep, memory: dict) -> torch.Tensor:
        """[N, 3] world: ``step``'s tool point (``step.tool``: object, keypoint) perceived now, in
        the hand, like a perceived keypoint (the prior's pixel on this view, lifted, read off a
        registered package where one is given; the residual of ``"<step>:tool"`` if CEM learned one)."""
        obj, kp = step.tool
        return self._perceive(robot, replace(step, name=f"{step.name}:tool", object=obj, keypoint=kp, orient="down",
                                             tool=None, motion=None, transition=None))[0]

    def accepts(self, reg, gap: float) -> bool:
        """Whether a trial reads its keypoint off registration ``reg`` whose keypoint lies ``gap``
        (m) from the nearest depth point."""
        return reg.fitness >= self.min_fitness and gap <= self.max_surface_gap

    def _perceive(self, robot: RobotView, step: TaskStep) -> tuple[torch.Tensor, torch.Tensor]:
        if self.pointer is None:
            raise ValueError(f"step {step.name!r} is perceived and the keypoint source has no pointing prior")
        views = robot.camera()
        base = robot.facts.base_pos.numpy().astype(float)
        ps, qs, rows = [], [], []
        arm = arm_spheres(robot.link_positions(), self.self_filter) if self.self_filter > 0 and self.models else None
        for e, view in enumerate(views):
            uv = self.pointer.pixel(step, view, e)
            p = prior = snap_to_object(view, lift(uv, view), self.table_z)
            row = {"uv": np.asarray(uv).tolist(), "prior_point": np.asarray(prior).tolist(),
                   "wrong_part": bool(getattr(self.pointer, "last_wrong", False))}
            model = self.models.get(step.object)
            names = self.aliases.get(step.object, {}).get(step.keypoint, (step.keypoint,))
            if model is not None and not model.has_keypoint(names):
                # the package cannot say where this keypoint is (a reconstruction has top and centre
                # only; a task's derived or tool keypoint may have no alias there): the prior's point stays
                row["registration"] = {"used": False, "failed": f"package {model.name!r} has none of the keypoints "
                                                                f"{list(names)}; it has {sorted(model.keypoints)}"}
            elif model is not None:
                try:
                    reg = register(model, view, prior, names, exclude=None if arm is None else arm[e],
                                   visibility=self.visibility)
                except PerceptionFailure as err:  # nothing to register against: the prior's point stays
                    row["registration"] = {"used": False, "failed": str(err)}
                else:
                    k = reg.pose[:3, :3] @ model.keypoint(names) + reg.pose[:3, 3]
                    gap = float(np.linalg.norm(view_points(view) - k, axis=-1).min())
                    used = self.accepts(reg, gap)
                    row["registration"] = {"fitness": reg.fitness, "rmse": reg.rmse, "coverage": reg.coverage,
                                           "surface_gap_m": gap, "used": used}
                    if used:
                        p = k
                        if model.fixture:
                            self.fixtures.setdefault((step.object, e), (reg.pose, step.name))
                earlier = self.fixtures.get((step.object, e))
                if (not row["registration"]["used"] and earlier is not None
                        and model.keypoint_name(names) in model.root_keypoints):
                    T, made_at = earlier
                    p = T[:3, :3] @ model.keypoint(names) + T[:3, 3]
                    row["registration"]["carried_from"] = made_at
            q = orientation(step.orient, view, p, base, getattr(step, "tilt", 0.0))
            ps.append(p)
            qs.append(q)
            rows.append(row | {"point": np.asarray(p).tolist(), "quat": np.asarray(q).tolist()})
        self.perceived[step.name] = rows
        pos = torch.as_tensor(np.stack(ps), dtype=torch.float32)
        quat = torch.as_tensor(np.stack(qs), dtype=torch.float32)
        if step.name in self.residuals:
            d = torch.as_tensor(self.residuals[step.name], dtype=torch.float32).reshape(1, 3, 1)
            pos = pos + (quat_to_matrix(quat) @ d)[..., 0]
        return pos, quat


def arm_spheres(links: torch.Tensor, radius: float, between: int = 3) -> np.ndarray:
    """[N, P, 4] spheres (centre, radius) covering the arm: ``links`` [N, L, 3] (chain order) and
    ``between`` points evenly on each segment between consecutive ones."""
    p = links.double().cpu().numpy()
    t = (np.arange(between + 1) / (between + 1))[None, None, :, None]
    pts = (p[:, :-1, None] + t * (p[:, 1:, None] - p[:, :-1, None])).reshape(len(p), -1, 3)
    pts = np.concatenate([pts, p[:, -1:]], 1)
    return np.concatenate([pts, np.full(pts.shape[:2] + (1,), float(radius))], -1)


def execute_task(robot: RobotView, steps: Sequence[TaskStep], keypoints: Callable, reacher,
                 previous: TaskStep | None = None, memory: dict | None = None,
                 after_step: Callable | None = None, before_step: Callable | None = None) -> dict:
    """Run ``steps`` in order from where the robot is. ``keypoints(robot, step, memory) -> (pos
    [N, 3], quat [N, 4])`` is asked when each step starts; ``previous``: the step that ran just
    before the first (for the transition). Returns per-step outcomes and the episode memory."""
    memory = {} if memory is None else memory
    outcomes: list[StepOutcome] = []
    steps = list(steps)
    for i, step in enumerate(steps):
        if before_step is not None:
            before_step(step)
        if hasattr(reacher, "set_step"):  # a reacher with one actuator per step
            reacher.set_step(step)
        pos, quat = keypoints(robot, step, memory)
        outcome, record = run_step(robot, step, pos, quat, reacher, previous, memory)
        if hasattr(keypoints, "hold_offset"):
            off = keypoints.hold_offset(step, memory)
            record.hold_offset = None if off is None else off.expand(robot.num_envs, 3).clone()
        user = next((s for s in steps[i + 1:] if s.tool is not None and s.tool[0] == step.object), None)
        if step.gripper == "open_then_close" and user is not None and hasattr(keypoints, "tool_point"):
            record.tool_offset = measure_tool(robot, keypoints.tool_point(robot, user, memory))
        outcomes.append(outcome)
        if after_step is not None:
            after_step(step, outcome)
        previous = step
    return {"steps": outcomes, "memory": memory}


def measure_tool(robot: RobotView, point: torch.Tensor) -> torch.Tensor:
    """[N, 3]: a tool point ``point`` [N, 3] (world) in the frame of the TCP now (its own FK)."""
    tcp_p, tcp_q = robot.tcp_pose()
    d = point.to(tcp_p) - tcp_p
    return (quat_to_matrix(tcp_q).transpose(-1, -2) @ d[..., None])[..., 0]

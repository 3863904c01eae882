"""Reachers: what drives the TCP to a waypoint, from the robot's own sensors (:class:`RobotView`).

:class:`ActuatorReacher` (the learned transformer actuator), :class:`IKReacher` (the scripted
reference) and :class:`AutoReacher` (the actuator where the waypoint lies in the attention spaces
it was trained on, IK elsewhere; the runner reports what each step used). :func:`load_reacher`
builds one by name, reading an actuator's training space from its checkpoint.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Literal, Sequence

import torch

from roboseek_ms.agents.clear_ik import ClearIK
from roboseek_ms.execute.robot import RobotFacts, RobotView, to_base
from roboseek_ms.execute.scripted import IKReachPolicy
from roboseek_ms.keypoints.attention import AttentionSpace
from roboseek_ms.policy.checkpoint import load_actuator, packaged_checkpoint
from roboseek_ms.tasks.reach import DEFAULT_ATTENTION_SPACES

ReacherKind = Literal["ik", "auto", "actuator"]
REACHERS = ("ik", "auto", "actuator")
MAX_LATENCY = 3
"""Control steps of actuation latency the scripted reacher is designed to stay stable under (the
range real arms' command paths show; DESIGN.md's proxy-real gap draws 1-3)."""


def stable_gain(max_latency: int = MAX_LATENCY, margin: float = 0.8) -> float:
    """The IK reacher's loop gain: each control step it commands ``gain`` times the joint error it
    reads, which the arm applies ``L`` steps later, so the error follows e[t+1] = e[t] - gain * e[t-L],
    whose roots stay inside the unit circle only for gain < 2 sin(pi / (2 (2L + 1))) (the delayed
    integrator's bound: 2 for L = 0, 1 for L = 1, 0.445 for L = 3); ``margin`` of that. The first
    stage's 0.7, chosen for one step of delay, oscillates at 2 and 3 steps (measured: Drawer
    Placing in proxy-real 5 of 20 with the robot gap, 18 of 20 without it)."""
    return margin * 2.0 * math.sin(math.pi / (2 * (2 * max_latency + 1)))


class IKReacher:
    """The scripted reference: IK to the waypoint, then joint steps towards the solution."""

    name = "ik"
    VIA_JUMP = 1.5
    """rad: a via point whose solution moves a joint further than this is dropped (a turn of the
    hand by 15 degrees near the Gen3's elbow limit takes up to about 1.4 rad)."""

    def __init__(self, facts: RobotFacts, gain: float | None = None):
        gain = stable_gain() if gain is None else float(gain)
        self.policy = IKReachPolicy(facts.uid, facts.arm_delta_limit, gain=gain)
        self.clear = ClearIK(facts.uid, facts.rest_qpos)

        def solve_clear(qpos, key_pos, key_quat):
            # IK whose joint-space path keeps every link out of the table (agents.clear_ik)
            qpos = qpos.double()
            b = qpos.shape[0]
            q, pe, re = self.clear.solve(qpos, key_pos, key_quat)
            # a via point is local: one the arm reaches only far away in joint space (another
            # branch: the flip sweeps the hand through the scene) or not at all is dropped, and
            # the arm stays where it is
            via = self._via if self._via is not None and self._via.shape[0] == b else torch.zeros(b, dtype=torch.bool)
            drop = via & ((pe >= 0.003) | (re >= 0.03) | ((q - qpos).abs().amax(-1) > self.VIA_JUMP))
            self.policy.ik_position_error = torch.where(drop, torch.full_like(pe, float("inf")), pe)
            self.policy.ik_rotation_error = re
            return torch.where(drop[:, None], qpos, q)

        self.policy.solve = solve_clear
        self._via: torch.Tensor | None = None
        self.last_used: torch.Tensor | None = None
        """[N] bool per control step: whether the learned actuator drove (never, here)."""

    def reset(self) -> None:
        self.policy._key = None

    def set_via(self, via: torch.Tensor | None) -> None:
        """[N] bool: which envs' current targets are via points (see :class:`Waypoint`)."""
        self._via = None if via is None else via.cpu().bool()

    @property
    def unreachable(self) -> torch.Tensor | None:
        """[N] bool: the last target's IK solution misses it (by 5 mm or 0.05 rad)."""
        pe, re = self.policy.ik_position_error, self.policy.ik_rotation_error
        return None if pe is None else (pe > 0.005) | (re > 0.05)

    def arm_action(self, robot: RobotView, pos: torch.Tensor, quat: torch.Tensor) -> torch.Tensor:
        pos_b, quat_b = to_base(robot.facts, pos.cpu(), quat.cpu())
        self.last_used = torch.zeros(pos.shape[0], dtype=torch.bool)
        return self.policy(robot.joint_positions().cpu(), pos_b, quat_b)[:, :-1]

    def covers(self, pos, quat) -> torch.Tensor:
        return torch.ones(pos.shape[0], dtype=torch.bool)


class ActuatorReacher:
    """The learned actuator: its inputs built from the arm's joints, the last action and the
    waypoint in the robot base frame. ``spaces``: the attention spaces it was trained on (for
    :class:`AutoReacher`)."""

    name = "actuator"

    def __init__(self, policy, spaces: Sequence[AttentionSpace] = ()):
        self.policy = policy
        self.n = policy.cfg.num_joints
        self.spaces = list(spaces)
        self.prev: torch.Tensor | None = None
        self.last_used: torch.Tensor | None = None

    def reset(self) -> None:
        self.prev = None

    @torch.no_grad()
    def arm_action(self, robot: RobotView, pos: torch.Tensor, quat: torch.Tensor) -> torch.Tensor:
        pos_b, quat_b = to_base(robot.facts, pos.cpu().float(), quat.cpu().float())
        q = robot.joint_positions()[:, : self.n].cpu().float()
        if self.prev is None or self.prev.shape[0] != q.shape[0]:
            self.prev = torch.zeros(q.shape[0], self.n)
        tcp_p, tcp_q = robot.tcp_pose()
        tcp_pb, tcp_qb = to_base(robot.facts, tcp_p, tcp_q)
        inputs = {"joint_sin": q.sin(), "joint_cos": q.cos(), "joint_pos": q, "prev_action": self.prev,
                  "keypoint_pose": torch.cat([pos_b, quat_b], -1).cpu().float(),
                  "tcp_pose": torch.cat([tcp_pb, tcp_qb], -1).cpu().float()}
        a = self.policy.act(inputs, deterministic=True)[0].clamp(-1, 1)
        self.prev = a
        self.last_used = torch.ones(q.shape[0], dtype=torch.bool)
        return a

    def covers(self, pos: torch.Tensor, quat: torch.Tensor) -> torch.Tensor:
        if not self.spaces:
            return torch.zeros(pos.shape[0], dtype=torch.bool)
        pos, quat = pos.cpu().float(), quat.cpu().float()
        return torch.stack([s.contains(pos, quat) for s in self.spaces]).any(0)


class AutoReacher:
    """The actuator for waypoints inside its training spaces, IK for the others (per env)."""

    name = "auto"

    def __init__(self, actuator: ActuatorReacher, ik: IKReacher):
        self.actuator, self.ik = actuator, ik
        self.last_used: torch.Tensor | None = None

    def reset(self) -> None:
        self.actuator.reset()
        self.ik.reset()

    @property
    def unreachable(self):
        return self.ik.unreachable

    def set_via(self, via: torch.Tensor | None) -> None:
        self.ik.set_via(via)

    def arm_action(self, robot: RobotView, pos, quat) -> torch.Tensor:
        pb, qb = to_base(robot.facts, pos.cpu().float(), quat.cpu().float())
        use = self.actuator.covers(pb, qb)
        a_act = self.actuator.arm_action(robot, pos, quat)
        a_ik = self.ik.arm_action(robot, pos, quat)
        self.last_used = use
        return torch.where(use[:, None], a_act, a_ik)

    def covers(self, pos, quat) -> torch.Tensor:
        return torch.ones(pos.shape[0], dtype=torch.bool)


class StepwiseReacher:
    """The actuator trained for each step (:mod:`roboseek_ms.loop.actuator_steps`) drives that
    step's motions (its transition in, its free-space move, its own motion); ``default`` drives a
    step without one. The executor names the step as it starts (:meth:`set_step`)."""

    name = "actuator"

    def __init__(self, per_step: dict[str, ActuatorReacher], default):
        self.per_step, self.default = dict(per_step), default
        self.current = default
        self.step: str | None = None

    def set_step(self, step) -> None:
        self.step = getattr(step, "name", step)
        self.current = self.per_step.get(self.step, self.default)

    def reset(self) -> None:
        self.current.reset()

    @property
    def last_used(self):
        return getattr(self.current, "last_used", None)

    @property
    def unreachable(self):
        return getattr(self.current, "unreachable", None)

    def set_via(self, via) -> None:
        if hasattr(self.current, "set_via"):
            self.current.set_via(via)

    def arm_action(self, robot: RobotView, pos, quat) -> torch.Tensor:
        return self.current.arm_action(robot, pos, quat)

    def covers(self, pos, quat) -> torch.Tensor:
        return self.current.covers(pos, quat)


def make_reacher(facts: RobotFacts, kind: str = "auto", policy=None, spaces: Sequence[AttentionSpace] = ()):
    """``ik``, ``actuator`` (``policy`` required) or ``auto``."""
    if kind == "ik":
        return IKReacher(facts)
    if kind not in ("actuator", "auto"):
        raise ValueError(f"unknown reacher {kind!r}; valid: {list(REACHERS)}")
    if policy is None:
        raise ValueError(f"reacher {kind!r} needs an actuator policy")
    act = ActuatorReacher(policy, spaces)
    return act if kind == "actuator" else AutoReacher(act, IKReacher(facts))


def training_spaces(meta: dict, robot: str) -> list[AttentionSpace]:
    """The attention spaces an actuator checkpoint was trained on, from its metadata: its
    ``attention_spaces`` (``roboseek train`` writes them), else its training config's centre and
    extents on ``robot``'s default Reach space, else (the packaged actuators, saved before
    checkpoints said so; their model cards give x 0.34-0.60 m, which holds today's default) the
    default space."""
    default = DEFAULT_ATTENTION_SPACES[robot]
    if meta.get("attention_spaces"):
        try:
            return [AttentionSpace.coerce(dict(s), default) for s in meta["attention_spaces"]]
        except (TypeError, ValueError) as e:
            raise ValueError(f"checkpoint: field 'attention_spaces' is not a list of attention spaces ({e})") from e
    train = (meta.get("runner_config") or {}).get("extra_config", {}).get("train") or meta.get("train") or {}
    over = {k: v for k, v in (("center_pos", train.get("attention_center")),
                              ("half_extents", train.get("attention_half_extents"))) if v is not None}
    return [AttentionSpace.coerce(over, default)]


def load_reacher(facts: RobotFacts, kind: str, checkpoint: Path | None = None, extra_spaces=(),
                 step_checkpoints: dict[str, Path] | None = None):
    """The executor's reacher by name; an actuator's training spaces are read from its checkpoint
    (:func:`training_spaces`), plus ``extra_spaces`` (where it was fine-tuned). With
    ``step_checkpoints`` ({step: checkpoint}, ``actuator`` or ``auto``) each step is driven by its
    own actuator (:class:`StepwiseReacher`), the others by ``checkpoint``'s."""
    if kind == "ik":
        return make_reacher(facts, "ik")
    if step_checkpoints:
        default = load_reacher(facts, kind, checkpoint, extra_spaces)
        per = {name: load_reacher(facts, kind, Path(path)) for name, path in step_checkpoints.items()}
        return StepwiseReacher(per, default)
    if kind not in REACHERS:
        raise ValueError(f"unknown reacher {kind!r}; valid: {list(REACHERS)}")
    path = checkpoint or packaged_checkpoint(facts.uid)
    policy, meta = load_actuator(path, robot=facts.uid)
    if policy.cfg.num_joints != facts.dof:
        raise ValueError(f"checkpoint {path}: {policy.cfg.num_joints} arm joints, robot {facts.uid} has {facts.dof}")
    try:
        spaces = training_spaces(meta, facts.uid) + list(extra_spaces)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from e
    return make_reacher(facts, kind, policy, spaces)

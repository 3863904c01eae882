"""IKER (Patel et al. 2025) as a Method, under the same boundary as RoboSeek.

What is ported (notes/baselines.md, sections 2 and 5.3): per stage a keypoint reward program
(:mod:`baselines.iker.program`; the VLM's part, written once per task by hand and frozen), policies
trained with PPO on those rewards in a simulated scene with domain randomisation, one per stage
(:mod:`baselines.iker.train`, :mod:`baselines.iker.world`), deployed on the robot through IK-based
control; the stages run in order, each handing off to the next, and a stage that failed is
re-issued a bounded number of times ("iterative": the next stage's reward once a stage is done,
the grasp's reward again when the grasp is lost).

At trial time the method sees the :class:`~roboseek_ms.execute.robot.RobotView` only. Keypoints
are the ones every method gets: each perceived step's from the pointing prior on this trial's
image, lifted with the robot's own depth (:class:`~roboseek_ms.execute.episode.KeypointSource`),
each derived step's from the step table's nominal offset in the frame where an earlier step's TCP
ended. A stage runs its policy (deterministic) on joints, TCP (own FK), gripper state and the
stage's keypoints relative to the TCP, until the program's done predicate holds on the same
readings or its budget is spent; a grasp closes the fingers physically, and the gripper's reading
says whether something is held (a grasp on nothing is re-issued: the keypoint perceived again
and the grasp's stages run again; a hold lost while carrying goes back to the grasp).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from pathlib import Path
from typing import Sequence

import torch

from baselines.iker.program import Program, load_program, program_for
from baselines.iker.train import StagePolicy, TrainConfig, rollout, train_stage
from baselines.iker.world import TASK_WORKSPACE, StageWorld, ee_delta_to_joint, obs_dim, observation
from roboseek_ms.eval.methods import TrialHooks, nominal_offsets
from roboseek_ms.execute.episode import KeypointSource
from roboseek_ms.execute.robot import RobotView, to_base
from roboseek_ms.execute.runner import HELD_OPENING, STOPPED, StepOutcome, StepRecord
from roboseek_ms.agents.model import robot_model
from roboseek_ms.tasks.motion import CLOSED, GRIP_STEPS, OPEN
from roboseek_ms.tasks.steps import TaskStep
from roboseek_ms.utils.geometry import quat_to_matrix
from roboseek_ms.utils.io import save_atomic

VERSION = 1
"""Bumped when training changes what a cached policy means."""
MAX_REISSUE = 2
"""Times a failed grasp (or a lost hold) is re-issued in one trial, per grasp step."""


def cache_root() -> Path:
    root = os.environ.get("ROBOSEEK_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "roboseek_ms")
    return Path(root) / "iker"


def task_steps_of(env_id: str, robot: str) -> tuple[TaskStep, ...]:
    """The task's step table (names, gripper modes, perceived or derived, nominal offsets): the task
    description every method is given; read from a library-world env that is closed at once
    (nothing of its state is used)."""
    from roboseek_ms.tasks.registry import make_task_env

    env = make_task_env(env_id, robot, "library")
    try:
        return tuple(env.unwrapped.task_steps)
    finally:
        env.close()


def train_program(program: Program, steps: Sequence[TaskStep], robot: str, cfg: TrainConfig,
                  stages: Sequence[str] | None = None, progress: bool = False) -> tuple[dict, dict]:
    """Every stage's policy in the program's order, each from where the previous one left the arm
    (the hand-off) in the same scenes. Returns (state dicts by stage, a report per stage)."""
    names = [s.name for s in program.stages] if stages is None else list(stages)
    policies, report, starts = {}, {}, None
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # a small MLP: one thread is faster than two shared ones
    try:
        for i, name in enumerate(names):
            stage = program.stage(name)
            world = StageWorld(program, stage, steps, robot, cfg.num_envs, seed=cfg.seed + i, starts=starts,
                               pool=cfg.pool, workspace=cfg.workspace)
            policy, stats = train_stage(world, TrainConfig(**{**cfg.as_dict(), "seed": cfg.seed + i}))
            pool = StageWorld(program, stage, steps, robot, cfg.pool, seed=cfg.seed + 1000 + i, starts=starts,
                              pool=cfg.pool, randomize=False, workspace=cfg.workspace)
            before = rollout(pool, None)
            after = rollout(pool, policy)
            starts = {"kp": after["kp"], "frame": after["frame"], "q": after["q"]}
            policies[name] = policy.state_dict()
            report[name] = {"env_steps": stats["env_steps"], "wall_s": round(stats["wall_s"], 1),
                            "done_before": float(before["done_any"].float().mean()),
                            "done_after": float(after["done_any"].float().mean())}
            if progress:
                print(f"iker: stage {name}: {report[name]}", flush=True)
    finally:
        torch.set_num_threads(threads)
    return policies, report


class IKERMethod:
    name = "iker"

    def __init__(self, program: str | Path | None = None, train: TrainConfig | dict | None = None,
                 max_reissue: int = MAX_REISSUE, cache_dir: str | Path | None = None, progress: bool = True, **_):
        self.program_path = Path(program) if program is not None else None
        self.train_cfg = train if isinstance(train, TrainConfig) else TrainConfig(**(train or {}))
        self.max_reissue = int(max_reissue)
        self.cache_dir = Path(cache_dir) if cache_dir is not None else None
        self.progress = progress
        self.program: Program | None = None
        self.policies: dict[str, StagePolicy] = {}
        self.report: dict = {}

    def config_digest(self, env_id: str) -> str | None:
        """sha256 over what the task's policies follow from: the reward program's text, the training
        budget and boxes (a task's layout box included) and ``VERSION``. The benchmark's config hash
        covers it, so that a changed program is a new cell. None where the task has no program."""
        from baselines.iker.program import ProgramError

        try:
            path = self.program_path or program_for(env_id)
        except ProgramError:
            return None
        cfg = self.train_cfg.as_dict()
        if cfg["workspace"] is None:
            cfg["workspace"] = TASK_WORKSPACE.get(env_id)
        h = hashlib.sha256(Path(path).read_bytes() + b"\0")
        h.update(json.dumps({"train": cfg, "version": VERSION}, sort_keys=True).encode())
        return h.hexdigest()

    # ------------------------------------------------------------------ offline
    def prepare(self, env_id: str, robot: str, step_names: Sequence[str]) -> dict:
        path = self.program_path or program_for(env_id)
        self.program = load_program(path, list(step_names), env_id)
        cfg = self.train_cfg
        if cfg.workspace is None and env_id in TASK_WORKSPACE:
            cfg = dataclasses.replace(cfg, workspace=TASK_WORKSPACE[env_id])
        train = {k: v for k, v in cfg.as_dict().items() if not (k == "workspace" and v is None)}
        key = hashlib.sha256(json.dumps({"program": self.program.digest, "train": train,
                                         "robot": robot, "env": env_id, "version": VERSION},
                                        sort_keys=True).encode()).hexdigest()[:16]
        cache = (self.cache_dir or cache_root()) / key / "policies.pt"
        t0 = time.perf_counter()
        if cache.exists():
            state = torch.load(cache, weights_only=True)
            cached = True
        else:
            steps = task_steps_of(env_id, robot)
            weights, report = train_program(self.program, steps, robot, cfg, progress=self.progress)
            state = {"weights": weights, "report": report, "train": cfg.as_dict()}
            save_atomic(state, cache)
            cached = False
        self.report = state["report"]
        self._load(state["weights"], robot)
        total = sum(r["env_steps"] for r in self.report.values())
        return {"program": str(path.name), "program_digest": self.program.digest, "policies": str(cache),
                "from_cache": cached, "train": cfg.as_dict(), "stages": self.report,
                "env_steps_total": total, "train_wall_s": round(sum(r["wall_s"] for r in self.report.values()), 1),
                "prepare_wall_s": round(time.perf_counter() - t0, 1),
                "training_world": "kinematic keypoint world (baselines.iker.world), domain randomised",
                "max_reissue": self.max_reissue}

    def _load(self, weights: dict, robot: str) -> None:
        self.policies = {}
        dof = robot_model(robot).chain.dof
        for st in self.program.stages:
            if st.name not in weights:
                continue
            p = StagePolicy(obs_dim(len(st.observe), dof), self.train_cfg.hidden, self.train_cfg.init_log_std)
            p.load_state_dict(weights[st.name])
            p.eval()
            self.policies[st.name] = p
        self.model = robot_model(robot)

    # ------------------------------------------------------------------ a trial
    def run_trial(self, robot: RobotView, steps: Sequence[TaskStep], pointer, hooks: TrialHooks) -> dict:
        source = KeypointSource(pointer, {}, nominal_offsets(steps))
        out = self.run_steps(robot, steps, source, hooks)
        self.last_trial = {"stages": out["stages"], "reissued": out["reissued"]}
        return {**out, "perceived": source.perceived}

    def run_steps(self, robot: RobotView, steps: Sequence[TaskStep], keypoints, hooks: TrialHooks | None = None,
                  stages: Sequence[str] | None = None) -> dict:
        """The program's stages for ``steps`` in order; ``keypoints(robot, step, memory) -> (pos,
        quat)`` gives each step's keypoint when the step (re)starts; ``stages``: only these."""
        hooks = hooks or TrialHooks()
        kp_name = {st: k for k, st in self.program.keypoints.items()}
        kp, frame, memory = {}, {}, {}
        outcomes, log = [], []
        reissued: dict[str, int] = {}
        holding_since: str | None = None  # the grasp step whose hold the hand carries
        i = 0
        while i < len(steps):
            step = steps[i]
            if hooks.before_step is not None:
                hooks.before_step(step)
            pos, quat = keypoints(robot, step, memory)
            if step.name in kp_name:
                kp[kp_name[step.name]] = pos.float()
                frame[kp_name[step.name]] = quat_to_matrix(quat.float())
            n_steps, held, lost = 0, None, False
            for stage in self.program.stages_of(step.name):
                if stages is not None and stage.name not in stages:
                    continue
                r = self._run_stage(robot, stage, kp, frame)
                n_steps += r["steps"]
                log.append({"step": step.name, "stage": stage.name, **r})
                if stage.end == "close":
                    held = r["held"]
                    holding_since = step.name if held else None
                elif stage.end == "open" or stage.gripper == "open":
                    holding_since = None
                elif holding_since is not None and not r["held"]:
                    lost = True  # the hold was lost while carrying
                    break
            if held is None:  # no grasp in this step: what the fingers hold at its end (open: nothing)
                held = log[-1].get("held", False) if log and "stage" in log[-1] else False
            tcp_p, tcp_q = robot.tcp_pose()
            held_t = torch.full((robot.num_envs,), bool(held))
            memory[step.name] = StepRecord(step.name, pos, quat, tcp_p, tcp_q, held_t)
            outcome = StepOutcome(step.name, [n_steps] * robot.num_envs, pos.tolist(), held_t.tolist())
            outcomes.append(outcome)
            if hooks.after_step is not None:
                hooks.after_step(step, outcome)
            grasp = any(s.end == "close" for s in self.program.stages_of(step.name))
            if grasp and not held and reissued.get(step.name, 0) < self.max_reissue:
                reissued[step.name] = reissued.get(step.name, 0) + 1
                log.append({"step": step.name, "reissue": "grasp not held"})
                self._go_home(robot)
                continue  # the grasp's stages again, from a fresh look
            if lost:
                back = holding_since
                holding_since = None
                if back is not None and reissued.get(back, 0) < self.max_reissue:
                    reissued[back] = reissued.get(back, 0) + 1
                    log.append({"step": step.name, "reissue": f"hold lost: back to {back}"})
                    self._go_home(robot)
                    i = [s.name for s in steps].index(back)
                    continue
            i += 1
        return {"steps": outcomes, "stages": log, "reissued": reissued}

    def _go_home(self, robot: RobotView, max_steps: int = 150) -> None:
        """Before a re-issued grasp looks again: fingers open, the arm back to its rest pose in
        joint steps (proprioception only), so that the camera sees the scene unoccluded (IKER
        re-queries from a fresh observation)."""
        facts = robot.facts
        for _ in range(max_steps):
            err = facts.rest_qpos.float() - robot.joint_positions().cpu().float()
            if float(err.abs().max()) < 0.02:
                break
            robot.command((0.4 * err / facts.arm_delta_limit.float()).clamp(-1, 1),
                          torch.full((robot.num_envs,), OPEN))

    def _held(self, robot: RobotView) -> bool:
        return bool((robot.gripper_opening().cpu() - robot.facts.gripper_min > HELD_OPENING).all())

    def _run_stage(self, robot: RobotView, stage, kp: dict, frame: dict) -> dict:
        """One stage's policy on the robot until its done predicate or its budget; then the
        stage's gripper action. Keypoints and the TCP in the robot's base frame, as in training."""
        policy = self.policies.get(stage.name)
        if policy is None:
            raise KeyError(f"iker: stage {stage.name!r} has no trained policy (prepare() trains them)")
        facts = robot.facts
        dof = facts.dof
        base_rot = quat_to_matrix(facts.base_quat.float())
        kb = {k: (v - facts.base_pos.float()) @ base_rot for k, v in kp.items()}
        fb = {k: base_rot.T @ v for k, v in frame.items()}
        rest = facts.rest_qpos.float()
        lower, upper = self.model.lower.float(), self.model.upper.float()
        half = ((upper - lower) / 2).clamp(max=torch.pi)
        g_cmd = OPEN if stage.gripper == "open" else CLOSED
        g_state = torch.full((robot.num_envs,), 1.0 if stage.gripper == "open" else 0.0)
        done = torch.zeros(robot.num_envs, dtype=torch.bool)
        t = 0
        for t in range(stage.max_steps + 1):
            q = robot.joint_positions().cpu().float()
            p, qt = robot.tcp_pose()
            p, qt = to_base(facts, p.cpu().float(), qt.cpu().float())
            rot = quat_to_matrix(qt)
            done = stage.done(p, rot, kb, fb, g_state).bool()
            if bool(done.all()) or t == stage.max_steps:
                break
            obs = observation(q, p, rot, [kb[k] for k in stage.observe], [fb[k] for k in stage.observe], g_state,
                              rest, half)
            arm = ee_delta_to_joint(self.model.chain, q[:, :dof], policy.mean_action(obs), facts.arm_delta_limit)
            robot.command(torch.where(done[:, None], torch.zeros_like(arm), arm),
                          torch.full((robot.num_envs,), g_cmd))
        used = t
        held = self._held(robot) if stage.gripper == "closed" else False  # open fingers hold nothing
        if stage.end in ("close", "open"):
            cmd = CLOSED if stage.end == "close" else OPEN
            prev = robot.gripper_opening().cpu()
            moving, still = False, 0
            for _ in range(GRIP_STEPS * 2):
                robot.command(torch.zeros(robot.num_envs, dof), torch.full((robot.num_envs,), cmd))
                used += 1
                now = robot.gripper_opening().cpu()
                step_moved = bool(((now - prev).abs() >= STOPPED).any())
                prev = now
                still = 0 if step_moved else still + 1
                if step_moved:
                    moving = True
                # stopped for two readings running: one still reading mid-close (latency, a noisy
                # reading) had ended the close early and called a grasp on nothing held
                elif (moving and still >= 2) or (cmd == OPEN and used - t >= GRIP_STEPS):
                    break
            held = self._held(robot) if stage.end == "close" else False
        p, qt = robot.tcp_pose()
        return {"steps": used, "done": bool(done.all()), "held": held,
                "tcp": [round(float(x), 4) for x in torch.cat([p[0], qt[0]]).tolist()]}

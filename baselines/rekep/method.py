"""ReKep (Huang et al., CoRL 2024) as a Method, under the same boundary as roboseek.

Ported from ReKep's ``main.py`` ``_execute`` loop (huangwl18/ReKep @ 7ec6480; ``notes/baselines.md``
sections 1.5 and 5.2), with the VLM's parts replaced (section 5.1):

- **keypoints**: the same pointing prior as roboseek and the planner (the VLM stand-in, or
  answers from a file) on the trial's first image, one answer per task step the program's
  ``keypoints`` name, lifted with the robot's own depth (:func:`~roboseek_ms.perception.camera.lift`,
  :func:`~roboseek_ms.perception.geometry.snap_to_object`, as the planner lifts). Then tracked as
  ReKep's solver models them: a keypoint on what the hand holds moves rigidly with the TCP (own
  FK), the others stay. ReKep tracks with DINOv2 feature matching (real) or the simulator's poses
  (sim); neither is available under the boundary without a tracker of our own.
- **constraint program**: a frozen folder in ReKep's format (:mod:`baselines.rekep.program`,
  ``programs/<task>/``), written by hand as the VLM's cached program.
- **the stage machine**: each iteration reads the TCP and joints, checks backtracking (a path
  constraint of the current stage violated by more than 0.10: back to the latest earlier stage
  without path constraints or whose path constraints hold), solves the sub-goal (for grasp
  stages moved back ``grasp_depth / 2`` along the approach axis) and the path
  (:mod:`baselines.rekep.solver`), executes at most ``ACTION_STEPS_PER_ITER`` waypoints and
  re-plans. When a stage's path is used up: a grasp stage moves ``grasp_depth`` forward and closes
  the gripper, a release stage opens it. Entering a grasp stage opens the gripper.
- **grasping is physical**: the fingers close and "held" is the finger reading (stopped short of
  fully closed, as the roboseek executor reads it); ``get_grasping_cost_by_keypoint_idx`` reads
  it. A grasp lost (the reading falls to closed-on-nothing) makes the stage's "still grasping"
  path constraint fail, which backtracks.
- **collision geometry**: the trial's depth point cloud at each re-plan, the table top, the
  robot (its own FK) and what it holds taken out (:func:`collision_cloud`).

The executor drives the TCP with the project's IK reacher through the path's waypoints (ReKep:
an OSC controller). Each task step the harness judges is a group of stages (``judged_steps``);
the judge scores a step when its last stage ends.
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Sequence

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from baselines.rekep.program import Program, ProgramError, load_program, program_dir
from baselines.rekep.solver import (BACKTRACK_TOLERANCE, PathSolver, Problem, Reachability, Scene, SolverBudget,
                                    SubgoalSolver, violations)
from roboseek_ms.eval.methods import TrialHooks
from roboseek_ms.execute.reachers import IKReacher
from roboseek_ms.execute.robot import RobotView
from roboseek_ms.execute.runner import HELD_OPENING, StepOutcome, run_waypoints
from roboseek_ms.perception.camera import lift
from roboseek_ms.perception.geometry import snap_to_object, view_points
from roboseek_ms.tasks.motion import CLOSED, GRIP_STEPS, OPEN, Waypoint
from roboseek_ms.tasks.steps import TaskStep

PROGRAM_FOR_TASK = {"RoboSeek-DrawerPlacing-v1": "drawer_placing", "RoboSeek-OvenPlacing-v1": "oven_placing",
                    "RoboSeek-MicrowavePlacing-v1": "microwave_placing", "RoboSeek-PourMilk-v1": "pour_milk",
                    "RoboSeek-Barbecue-v1": "barbecue", "RoboSeek-PourFood-v1": "pour_food",
                    "RoboSeek-DrawerPickOut-v1": "drawer_pick_out", "RoboSeek-ScoopCereal-v1": "scoop_cereal"}
ACTION_STEPS_PER_ITER = 5
"""Waypoints executed per re-plan (ReKep's ``action_steps_per_iter``)."""
GRASP_DEPTH = 0.03
"""m: ReKep's ``grasp_depth`` (0.10 for Fetch's frame, whose origin sits behind the fingers), for
our TCP, which is between the fingertips: back 1.5 cm, then 3 cm forward before closing."""
MAX_BACKTRACKS = 3
"""More backtracks than this in a trial is a backtrack loop: the trial stops."""
MAX_ITERS_PER_STAGE = 15
"""Re-plans per stage before the stage is given up (ReKep loops until the path is used up)."""
INTERMEDIATE_TOL = (0.01, 0.10, 10)
"""m, rad, control steps for an intermediate waypoint (ReKep: 10 cm / 5 deg, 10 OSC steps, where
one OSC step moves the hand centimetres; our IK reacher closes a fraction of the joint error per
20 Hz step, and with a 10 cm or even a 3 cm threshold it "reached" waypoints 5 cm apart after one
step each, so that 5 waypoints moved the hand a centimetre per re-plan)."""
FINAL_TOL = (0.01, 0.05, 40)
"""m, rad, control steps for a stage's last waypoint (ReKep: 3 cm / 3 deg, 40 steps; its grasps
are assisted, ours physical)."""
ARRIVED = (0.02, 0.3)
"""m, rad: a TCP this near its sub-goal has used up the stage's path (ours; see the loop)."""
WORKSPACE = (np.array([0.1, -0.7, 0.0]), np.array([1.0, 0.7, 0.7]))
"""World bounds of the pose search (the table in front of the robot)."""
TABLE_Z = 0.0
ROBOT_RADIUS = 0.07
"""m around the arm's links (own FK) where depth points are the robot's."""
HELD_RADIUS = 0.12
"""m around the TCP where depth points are what the hand holds."""


def hand_points() -> np.ndarray:
    """The gripper's collision points in the TCP frame (z the approach axis, y the closing axis):
    the fingers and the body behind them, 3 cm up to 15 cm back from the fingertips."""
    pts = []
    for z in (-0.03, -0.07, -0.11, -0.15):
        pts += [(0.0, 0.0, z), (0.0, 0.045, z), (0.0, -0.045, z), (0.03, 0.0, z), (-0.03, 0.0, z)]
    return np.array(pts)


def collision_cloud(robot: RobotView, reach: Reachability, holding: bool) -> np.ndarray:
    """The depth points the path may not come near (module docstring), on a 1 cm grid."""
    view = robot.camera()[0]
    pts = view_points(view)
    lo, hi = WORKSPACE
    pts = pts[np.all((pts >= lo) & (pts <= hi), -1) & (pts[:, 2] > TABLE_Z + 0.01)]
    q = robot.joint_positions()[0].double()
    links = reach.model.chain.forward(q[None], all_links=True)
    origins = np.stack([t[0, :3, 3].numpy() for t in links.values()]) @ reach.base_R.T + reach.base_p
    seg = [origins[i] + (origins[i + 1] - origins[i]) * s for i in range(len(origins) - 1) for s in np.linspace(0, 1, 6)]
    from scipy.spatial import cKDTree

    if len(pts):
        near = cKDTree(np.array(seg)).query(pts, k=1)[0] <= ROBOT_RADIUS
        pts = pts[~near]
    if holding and len(pts):
        tcp = origins[-1]
        pts = pts[np.linalg.norm(pts - tcp, axis=-1) > HELD_RADIUS]
    if not len(pts):
        return pts
    return np.unique(np.round(pts / 0.01), axis=0) * 0.01


def _rot(quat_wxyz) -> Rotation:
    w, x, y, z = (float(v) for v in quat_wxyz)
    return Rotation.from_quat([x, y, z, w])


def _quat(rot: Rotation) -> torch.Tensor:
    x, y, z, w = rot.as_quat()
    return torch.tensor([[w, x, y, z]], dtype=torch.float32)


def _answer_name(k: dict) -> str:
    return f"{k['step']}:tool" if k.get("tool") else k["step"]


class ReKepMethod:
    """ReKep with its VLM's parts replaced (module docstring). ``program``: a program folder
    (default: the task's frozen one in ``programs/``)."""

    name = "rekep"

    def __init__(self, program=None, budget: SolverBudget | None = None, seed: int = 0, **_):
        self.program_path = program
        self.budget = budget or SolverBudget()
        self.seed = int(seed)
        self.program: Program | None = None

    def program_folder(self, env_id: str):
        if self.program_path is not None:
            return self.program_path
        if env_id not in PROGRAM_FOR_TASK:
            raise ProgramError(f"rekep: no constraint program for task {env_id!r}; have {sorted(PROGRAM_FOR_TASK)}")
        return program_dir(PROGRAM_FOR_TASK[env_id])

    def config_digest(self, env_id: str) -> str | None:
        """sha256 over the task's program files (name and content): the benchmark's config hash
        covers it, so that a changed program is a new cell. None where the task has no program."""
        import hashlib
        from pathlib import Path

        try:
            folder = Path(self.program_folder(env_id))
        except ProgramError:
            return None
        h = hashlib.sha256()
        for f in sorted(folder.iterdir()):
            if f.is_file() and f.name != "README.md":
                h.update(f.name.encode() + b"\0" + f.read_bytes() + b"\0")
        return h.hexdigest()

    def prepare(self, env_id: str, robot: str, step_names: Sequence[str]) -> dict:
        path = self.program_path
        if path is None:
            path = self.program_folder(env_id)
        self.program = prog = load_program(path)
        meta_path = prog.path / "metadata.json"
        for field, names in (("judged_steps", [st.judged_step for st in prog.stages]),
                             ("keypoints", [k["step"] for k in prog.keypoints])):
            bad = sorted(set(names) - set(step_names))
            if bad:
                raise ProgramError(f"{meta_path}: field {field!r} names steps {bad} the task {env_id} does not have "
                                   f"(its steps: {list(step_names)})")
        return {"program": prog.path.name, "num_stages": len(prog.stages), "grasp_keypoints": prog.meta["grasp_keypoints"],
                "release_keypoints": prog.meta["release_keypoints"], "budget": vars(self.budget),
                "grasp_depth_m": GRASP_DEPTH, "grasping": "physical", "keypoint_tracking": "rigid with the hand (own FK)"}

    # ------------------------------------------------------------------ trial
    def run_trial(self, robot: RobotView, steps: Sequence[TaskStep], pointer, hooks: TrialHooks) -> dict:
        if robot.num_envs != 1:
            raise ValueError(f"rekep runs one env at a time (its solvers are per pose), got {robot.num_envs}")
        if self.program is None:
            raise RuntimeError("rekep: prepare() was not called")
        return _Trial(self, robot, {s.name: s for s in steps}, pointer, hooks).run()


class _Trial:
    def __init__(self, m: ReKepMethod, robot: RobotView, steps: dict, pointer, hooks: TrialHooks):
        self.m, self.robot, self.steps, self.pointer, self.hooks = m, robot, steps, pointer, hooks
        self.prog = m.program
        for i, k in enumerate(self.prog.keypoints):
            if k.get("tool") and steps[k["step"]].tool is None:
                raise ProgramError(f"{self.prog.path / 'metadata.json'}: field 'keypoints', entry {i}: 'tool' is set "
                                   f"but step {k['step']!r} acts with no tool (TaskStep.tool is None)")
        f = robot.facts
        self.reach = Reachability(f.uid, f.base_pos.numpy(), f.base_quat.numpy(), f.rest_qpos.numpy())
        self.subgoal = SubgoalSolver(self.reach, m.budget, m.seed)
        self.path = PathSolver(self.reach, m.budget, m.seed)
        self.reacher = IKReacher(f)
        self.grip = OPEN
        self.held_object: str | None = None
        self.log: list[dict] = []
        self.budget = sum(int(s.budget) for s in steps.values()) * 2
        """Control steps for the whole trial: twice the task's step budgets (the planner's
        transitions come on top of its steps' budgets too)."""

    # -------------------------------------------------------------- sensing
    def tcp(self) -> tuple[np.ndarray, Rotation]:
        p, q = self.robot.tcp_pose()
        return p[0].double().numpy(), _rot(q[0])

    def fingers_hold(self) -> bool:
        f = self.robot.facts
        return float(self.robot.gripper_opening()[0]) - f.gripper_min > HELD_OPENING

    def propose(self) -> tuple[np.ndarray, dict]:
        view = self.robot.camera()[0]
        answers, rows = {}, {}
        for k in self.prog.keypoints:
            name = _answer_name(k)
            if name not in answers:
                uv = self.pointer.pixel(self.query(k), view, 0)
                answers[name] = snap_to_object(view, lift(uv, view), TABLE_Z)
                rows[name] = {"uv": np.asarray(uv).tolist(), "point": np.asarray(answers[name]).tolist(),
                              "wrong_part": bool(getattr(self.pointer, "last_wrong", False))}
        return np.stack([answers[_answer_name(k)] for k in self.prog.keypoints]).astype(float), rows

    def query(self, k: dict) -> TaskStep:
        """What the prior is asked for keypoint entry ``k``: its step's keypoint, or with
        ``"tool": true`` the step's tool point (``TaskStep.tool``: the object and keypoint the
        step acts with, asked as the pseudo step ``<step>:tool``, as the roboseek executor asks)."""
        step = self.steps[k["step"]]
        if not k.get("tool"):
            return step
        obj, kp = step.tool
        return replace(step, name=f"{step.name}:tool", object=obj, keypoint=kp, orient="down", tool=None, motion=None,
                       transition=None)

    def track(self, kps: np.ndarray, T_prev: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Move the held object's keypoints with the hand from ``T_prev`` to now."""
        p, r = self.tcp()
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = r.as_matrix(), p
        if self.held_object is not None:
            mov = self.movable()
            rel = T @ np.linalg.inv(T_prev)
            kps = kps.copy()
            kps[mov] = kps[mov] @ rel[:3, :3].T + rel[:3, 3]
        return kps, T

    def movable(self) -> np.ndarray:
        return np.array([k["object"] == self.held_object for k in self.prog.keypoints])

    def update_grasp(self) -> None:
        """A held object whose fingers read closed-on-nothing is lost (proprioception)."""
        if self.held_object is not None and not self.fingers_hold():
            self.log.append({"event": "grasp_lost", "object": self.held_object, "t": self.robot.time()})
            self.held_object = None
        self.prog.grasp_state.clear()
        if self.held_object is not None:
            self.prog.grasp_state[self.held_object] = True

    # -------------------------------------------------------------- motion
    def drive(self, waypoints: list[Waypoint]) -> dict:
        left = max(1, self.budget - self.robot.time())
        return run_waypoints(self.robot, waypoints, self.reacher, torch.ones(1, dtype=torch.bool),
                             budget=min(left, sum(w.hold or w.max_steps for w in waypoints)))

    def gripper(self, cmd: float, grasp: bool = False) -> dict:
        p, r = self.tcp()
        self.grip = cmd
        return self.drive([Waypoint(torch.tensor(p[None], dtype=torch.float32), _quat(r), cmd, hold=GRIP_STEPS,
                                    grasp=grasp)])

    def follow(self, pos: np.ndarray, rot: Rotation, final: bool) -> None:
        ws = []
        for i in range(len(pos)):
            tol, rtol, n = FINAL_TOL if final and i == len(pos) - 1 else INTERMEDIATE_TOL
            ws.append(Waypoint(torch.tensor(pos[i][None], dtype=torch.float32), _quat(rot[i]), self.grip, tol, n,
                               rot_tol=rtol))
        self.drive(ws)

    # -------------------------------------------------------------- the loop
    def backtrack_target(self, s: int, kps: np.ndarray, ee: np.ndarray) -> int | None:
        """ReKep: a path constraint of stage ``s`` violated by more than 0.10 sends it back to
        the latest earlier stage with no path constraints or whose path constraints hold."""
        st = self.prog.stages[s]
        if s == 0 or not st.path or violations(st.path, ee, kps).max() <= BACKTRACK_TOLERANCE:
            return None
        for j in range(s - 1, -1, -1):
            pj = self.prog.stages[j].path
            if not pj or violations(pj, ee, kps).max() <= BACKTRACK_TOLERANCE:
                return j
        return 0

    def run(self) -> dict:
        kps, perceived = self.propose()
        _, T_prev = self.track(kps, np.eye(4))
        stages = self.prog.stages
        outcomes: dict[str, StepOutcome] = {}
        group_start: dict[str, int] = {}
        s, backtracks, stop = 0, 0, None
        t0 = time.time()
        entered = None
        while s < len(stages) and stop is None:
            st = stages[s]
            step = self.steps[st.judged_step]
            if entered != s:
                entered = s
                self.subgoal.reset()
                self.path.reset()
                first_of_group = s == 0 or stages[s - 1].judged_step != st.judged_step
                if first_of_group:
                    group_start[step.name] = self.robot.time()
                    if self.hooks.before_step is not None:
                        self.hooks.before_step(step)
                if st.grasp_keypoint != -1:
                    self.gripper(OPEN)
                    self.held_object = None
                iters, goal_kp = 0, None
            kps, T_prev = self.track(kps, T_prev)
            self.update_grasp()
            ee, _ = self.tcp()
            back = self.backtrack_target(s, kps, ee)
            if back is not None:
                backtracks += 1
                self.log.append({"event": "backtrack", "from": s + 1, "to": back + 1, "t": self.robot.time()})
                if backtracks > MAX_BACKTRACKS:
                    stop = "backtrack_loop"
                    break
                s = back
                continue
            if self.robot.time() >= self.budget:
                stop = "timeout"
                break
            if iters >= MAX_ITERS_PER_STAGE:
                stop = "stage_iterations"
                break
            iters += 1
            obstacles = Scene(collision_cloud(self.robot, self.reach, self.held_object is not None), hand_points())
            p_now, r_now = self.tcp()
            self.reach.seed = self.robot.joint_positions()[0].double().numpy()
            pr = Problem(p_now, r_now, kps, self.movable(), st.subgoal, st.path, st.grasp_keypoint != -1, obstacles,
                         *WORKSPACE)
            sg = self.subgoal.solve(pr)
            goal_p, goal_r = sg.pos, sg.rot
            if st.grasp_keypoint != -1:  # ReKep: the sub-goal moved back grasp_depth / 2 along the approach
                goal_p = goal_p - GRASP_DEPTH / 2 * goal_r.as_matrix()[:, 2]
            goal_kp = sg.pos
            path = self.path.solve(pr, goal_p, goal_r)
            self.log.append({"stage": s + 1, "iter": iters, "t": self.robot.time(), "subgoal_ok": sg.success,
                             "subgoal": np.round(goal_p, 4).tolist(), "subgoal_terms": sg.debug,
                             "path_ok": path.success, "path_terms": path.debug, "waypoints": len(path.positions),
                             "tcp": np.round(p_now, 4).tolist(), "path_head": np.round(path.positions[:5], 3).tolist()})
            used_up = len(path.positions) <= ACTION_STEPS_PER_ITER
            n = min(ACTION_STEPS_PER_ITER, len(path.positions))
            self.follow(path.positions[:n], path.rotations[:n], final=used_up)
            if not used_up:  # (ours) or the TCP is at the sub-goal already: a re-plan whose path
                # only turns the hand by the solver's drift between warm starts is used up too
                p, r = self.tcp()
                used_up = (np.linalg.norm(p - goal_p) <= ARRIVED[0]
                           and (r.inv() * goal_r).magnitude() <= ARRIVED[1])
            if not used_up:
                continue
            # the stage's path is used up: its gripper action, then the next stage
            held = None
            if st.grasp_keypoint != -1:
                p, r = self.tcp()
                fwd = p + GRASP_DEPTH * r.as_matrix()[:, 2]
                self.follow(fwd[None], Rotation.from_quat([r.as_quat()]), final=True)
                res = self.gripper(CLOSED, grasp=True)
                held = bool(res["held"][0]) or self.fingers_hold()
                self.held_object = self.prog.keypoint_object(st.grasp_keypoint) if held else None
                kps, T_prev = self.track(kps, self.tcp_T())
            if st.release_keypoint != -1:
                self.gripper(OPEN)
                self.held_object = None
            last_of_group = s == len(stages) - 1 or stages[s + 1].judged_step != st.judged_step
            if last_of_group:
                gp = st.grasp_keypoint
                at = kps[gp] if gp != -1 else goal_kp
                out = StepOutcome(step.name, [self.robot.time() - group_start[step.name]], [list(map(float, at))],
                                  [bool(self.fingers_hold()) if held is None else held])
                outcomes[step.name] = out
                if self.hooks.after_step is not None:
                    self.hooks.after_step(step, out)
            s += 1
        if stop is not None:
            self.log.append({"event": "stopped", "cause": stop, "stage": s + 1, "t": self.robot.time()})
        cause = {"backtrack_loop": "backtrack_loop", "timeout": "timeout", "stage_iterations": "timeout"}.get(stop)
        return {"steps": list(outcomes.values()), "perceived": perceived, "stopped": cause, "rekep": {
            "stages_done": s, "backtracks": backtracks, "stopped": stop, "wall_s": time.time() - t0,
            "log": self.log}}

    def tcp_T(self) -> np.ndarray:
        p, r = self.tcp()
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = r.as_matrix(), p
        return T

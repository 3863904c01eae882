"""The ReKep-style baseline (baselines/rekep): its solvers on hand-made constraints (no simulator),
its constraint programs (ReKep's file format, checked), one step in the library world with
oracle keypoints (an upper bound), and the boundary in proxy-real."""

import ast
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from baselines.rekep.program import ProgramError, load_program, program_dir
from baselines.rekep.solver import (CONSTRAINT_TOLERANCE, IKResult, PathSolver, Problem, Scene, SolverBudget,
                                    SubgoalSolver, dense_poses, transform_keypoints)

ROOT = Path(__file__).resolve().parents[1]
DOWN = Rotation.from_euler("x", np.pi)  # the TCP pointing down


class FreeReach:
    """Every pose reachable in 0 descents (the solvers' reachability, without a robot)."""

    max_iters = 20
    rest = np.zeros(7)

    def __call__(self, Ts):
        return [IKResult(True, 0, np.zeros(7)) for _ in Ts]


def _problem(**kw):
    base = dict(tcp_pos=np.array([0.4, -0.1, 0.3]), tcp_rot=DOWN, keypoints=np.array([[0.5, 0.05, 0.1], [0.45, -0.1, 0.28]]),
                movable=np.array([False, False]))
    return Problem(**{**base, **kw})


# ---------------------------------------------------------------- solvers
def test_subgoal_solver_satisfies_a_hand_made_constraint_set():
    above = lambda ee, k: np.linalg.norm(ee - (k[0] + np.array([0.0, 0.0, 0.10]))) - 0.015  # 10 cm above kp 0, 1.5 cm
    not_past = lambda ee, k: ee[0] - 0.49  # and x at most 0.49 (1 cm short of straight above it)
    pr = _problem(subgoal_constraints=[above, not_past])
    res = SubgoalSolver(FreeReach(), SolverBudget(subgoal_maxfun=300, local_maxiter=60)).solve(pr)
    assert res.success, res.debug
    assert above(res.pos, pr.keypoints) <= CONSTRAINT_TOLERANCE and not_past(res.pos, pr.keypoints) <= CONSTRAINT_TOLERANCE
    # ... and nowhere further than it must be: the regulariser keeps it near the current pose
    assert np.linalg.norm(res.pos - np.array([0.49, 0.05, 0.2])) < 0.02
    assert res.rot.inv().__mul__(DOWN).magnitude() < 0.1


def test_subgoal_solver_moves_a_held_keypoint_with_the_hand():
    # keypoint 1 is held 2 cm below the TCP; it is to go to (0.6, 0.1, 0.15)
    kp = np.array([[0.5, 0.05, 0.1], [0.4, -0.1, 0.28]])
    target = np.array([0.6, 0.1, 0.15])
    at = lambda ee, k: np.linalg.norm(k[1] - target)
    pr = _problem(keypoints=kp, movable=np.array([False, True]), subgoal_constraints=[at])
    res = SubgoalSolver(FreeReach(), SolverBudget(subgoal_maxfun=300)).solve(pr)
    assert res.success, res.debug
    T_new = np.eye(4)
    T_new[:3, :3], T_new[:3, 3] = res.rot.as_matrix(), res.pos
    moved = transform_keypoints(T_new, kp, pr.movable, pr.T_now)
    assert np.linalg.norm(moved[1] - target) < 1e-3
    assert np.allclose(moved[0], kp[0])  # what is not held stays


def test_path_solver_keeps_a_path_constraint_the_straight_line_breaks():
    # from y = -0.2 to y = +0.2 at the same height, at least 8 cm (in x-y) from a keypoint midway
    kp = np.array([[0.4, 0.0, 0.2]])
    away = lambda ee, k: 0.08 - np.linalg.norm(ee[:2] - k[0][:2])
    start, goal = np.array([0.4, -0.2, 0.2]), np.array([0.4, 0.2, 0.2])
    pr = Problem(start, DOWN, kp, np.array([False]), path_constraints=[away])
    straight, _ = dense_poses([start, goal], [DOWN, DOWN])
    assert max(away(p, kp) for p in straight) > 0.07  # the line goes through it
    res = PathSolver(FreeReach(), SolverBudget(path_maxfun=300)).solve(pr, goal, DOWN)
    assert res.success, res.debug
    assert np.allclose(res.positions[-1], goal)
    assert max(away(p, kp) for p in res.positions) <= 0.01  # the executed waypoints go round it
    assert np.linalg.norm(np.diff(np.vstack([start, res.positions]), axis=0), axis=-1).max() <= 0.0501


def test_collision_cost_is_the_hinged_distance_to_the_cloud():
    scene = Scene(np.array([[0.0, 0.0, 0.0]]), np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -0.3]]))
    T = np.eye(4)
    T[:3, 3] = [0.04, 0.0, 0.0]
    assert scene.collision(T, 0.10) == pytest.approx(0.06)  # only the first point is within 10 cm
    assert Scene(None, scene.hand_points).collision(T, 0.10) == 0.0


# ---------------------------------------------------------------- constraint programs
def test_the_frozen_drawer_program_loads_and_reads_the_grasp_state():
    prog = load_program(program_dir("drawer_placing"))
    assert len(prog.stages) == prog.meta["num_stages"] == 6
    assert [s.grasp_keypoint for s in prog.stages] == [0, -1, 1, -1, -1, -1]
    assert all(len(s.subgoal) == 1 for s in prog.stages if s.grasp_keypoint != -1)
    assert "before any roboseek or" in (program_dir("drawer_placing") / "README.md").read_text()
    holding = prog.stages[1].path[0]  # "keep holding the handle"
    kp = np.zeros((3, 3))
    assert holding(np.zeros(3), kp) == 1.0
    prog.grasp_state["drawer"] = True
    assert holding(np.zeros(3), kp) == 0.0


@pytest.mark.parametrize("edit, says", [
    (lambda d: (d / "stage1_subgoal_constraints.txt").write_text("import os\n"), ["stage1_subgoal_constraints.txt", "'import'"]),
    (lambda d: (d / "stage3_subgoal_constraints.txt").write_text(
        "def grab(end_effector, keypoints):\n    return 0.0\n"), ["stage3_subgoal_constraints.txt", "'grab'"]),
    (lambda d: (d / "stage2_path_constraints.txt").write_text(
        "def stage2_path_constraint1(end_effector, keypoints):\n    return keypoints[9][0]\n"),
     ["stage2_path_constraints.txt", "'stage2_path_constraint1'", "IndexError"]),
    (lambda d: (d / "stage1_subgoal_constraints.txt").write_text(
        "def stage1_subgoal_constraint1(end_effector, keypoints):\n    return 0.0\n"
        "def stage1_subgoal_constraint2(end_effector, keypoints):\n    return 0.0\n"),
     ["stage1_subgoal_constraints.txt", "exactly one"]),
    (lambda d: (d / "stage5_subgoal_constraints.txt").write_text(
        "def stage5_subgoal_constraint1(end_effector, keypoints):\n    return keypoints[0]\n"),
     ["stage5_subgoal_constraints.txt", "finite scalar"]),
    (lambda d: (d / "stage4_subgoal_constraints.txt").unlink(), ["stage4_subgoal_constraints.txt", "no such file"]),
    (lambda d: _meta(d, grasp_keypoints=[0, -1]), ["metadata.json", "'grasp_keypoints'"]),
    (lambda d: _meta(d, release_keypoints=[-1, 7, -1, 1, -1, -1]), ["metadata.json", "'release_keypoints'", "7"]),
    (lambda d: _meta(d, keypoints=[{"step": "grasp_handle", "object": "drawer", "tool": "lip"}] * 3),
     ["metadata.json", "'keypoints', entry 0", "'tool'", "'lip'"]),
])
def test_a_bad_program_is_refused_naming_file_and_function(tmp_path, edit, says):
    d = tmp_path / "prog"
    shutil.copytree(program_dir("drawer_placing"), d)
    edit(d)
    with pytest.raises(ProgramError) as e:
        load_program(d)
    for s in says:
        assert s in str(e.value)


def _meta(d: Path, **kw) -> None:
    m = json.loads((d / "metadata.json").read_text())
    (d / "metadata.json").write_text(json.dumps({**m, **kw}))


# ---------------------------------------------------------------- the boundary
def test_rekep_reads_the_world_only_through_the_robot_view():
    """No module of the baseline names the env, its scene or the task's ground truth."""
    banned = {"unwrapped", "scene", "keypoint_pose", "step_keypoint_pose", "get_state_dict", "evaluate", "agent"}
    for f in sorted((ROOT / "baselines" / "rekep").glob("*.py")):
        tree = ast.parse(f.read_text())
        names = {n.attr for n in ast.walk(tree) if isinstance(n, ast.Attribute)}
        names |= {a.name for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) for a in n.names}
        mods = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
        assert not names & banned, (f.name, names & banned)
        assert not {m for m in mods if m and (m.startswith("roboseek_ms.tasks.") and m != "roboseek_ms.tasks.motion"
                                              and m != "roboseek_ms.tasks.steps")}, (f.name, mods)


@pytest.mark.slow
def test_in_proxy_real_rekep_gets_the_robot_view_and_plans_from_it():
    from baselines.rekep.method import ReKepMethod, _Trial, collision_cloud
    from roboseek_ms.eval.methods import TrialHooks
    from roboseek_ms.eval.task import EvalCmd, TaskTrials
    from roboseek_ms.execute.robot import BoundaryError, RobotView

    seen = {}

    class Spy(ReKepMethod):
        def run_trial(self, robot, steps, pointer, hooks):
            seen["robot"] = robot
            t = _Trial(self, robot, {s.name: s for s in steps}, pointer, TrialHooks())
            seen["kps"], _ = t.propose()
            seen["cloud"] = collision_cloud(robot, t.reach, holding=False)
            return {"steps": []}

    with TaskTrials(EvalCmd(method="rekep", world="proxy-real", trials=1, seed=20_000, progress=False)) as tt:
        tt.method = Spy()
        tt.method.prepare(tt.cfg.env, tt.cfg.robot, tt.env.unwrapped.step_names)
        tt.run(0)
    robot = seen["robot"]
    assert type(robot) is RobotView
    for name in ("unwrapped", "scene", "keypoint_pose"):
        with pytest.raises(BoundaryError):
            getattr(robot, name)
    assert seen["kps"].shape == (3, 3) and np.allclose(seen["kps"][0], seen["kps"][2])
    cloud = seen["cloud"]
    assert len(cloud) > 100 and cloud[:, 2].min() > 0.0  # the table top taken out
    # the robot taken out of its own collision cloud: nothing near the TCP at rest
    tcp = robot.tcp_pose()[0][0].numpy()
    assert np.linalg.norm(cloud - tcp, axis=-1).min() > 0.05


# ---------------------------------------------------------------- one step, library world, oracle keypoints
@pytest.mark.slow
def test_rekep_grasps_the_banana_in_the_library_world_with_oracle_keypoints(tmp_path):
    """An upper bound (ORACLE keypoints: the VLM stand-in with no pixel noise and no wrong parts,
    in the library world): a one-stage program, the banana's grasp, must hold the banana."""
    from baselines.rekep.method import ReKepMethod
    from roboseek_ms.eval.task import EvalCmd, TaskTrials

    d = tmp_path / "grasp_banana"
    d.mkdir()
    (d / "metadata.json").write_text(json.dumps({
        "num_stages": 1, "grasp_keypoints": [0], "release_keypoints": [-1], "judged_steps": ["grasp_banana"],
        "keypoints": [{"step": "grasp_banana", "object": "banana"}]}))
    (d / "stage1_subgoal_constraints.txt").write_text(
        "def stage1_subgoal_constraint1(end_effector, keypoints):\n    return np.linalg.norm(end_effector - keypoints[0])\n")
    cmd = EvalCmd(method="rekep", world="library", trials=1, seed=0, pixel_noise=0.0, wrong_part_prob=0.0, progress=False)
    with TaskTrials(cmd) as tt:
        tt.method = ReKepMethod(program=d)
        tt.method.prepare(cmd.env, cmd.robot, tt.env.unwrapped.step_names)
        trial = tt.run(0)
    assert list(trial["steps"]) == ["grasp_banana"]
    assert trial["steps"]["grasp_banana"]["held"] and trial["step_success"]["grasp_banana"], trial["steps"]


def test_a_method_that_stops_a_trial_names_the_cause_of_the_step_it_stopped_in():
    from roboseek_ms.eval.store import StepInfo, step_rows

    steps = [StepInfo("grasp_handle", "open_then_close", 170), StepInfo("open_drawer", "closed", 80),
             StepInfo("grasp_banana", "open_then_close", 170)]
    rec = {"success": False, "keypoint_error_m": 0.02, "control_steps": 60, "held": False, "actuator_fraction": None}
    trial = {"seed": 1, "success": False, "error": None, "steps": {"grasp_handle": rec}, "method_stop": "backtrack_loop"}
    assert [r["failure_cause"] for r in step_rows(steps, trial)] == ["grasp_missed", "backtrack_loop", "not_run"]
    trial["method_stop"] = None  # a method that says nothing: the harness's own
    assert [r["failure_cause"] for r in step_rows(steps, trial)] == ["grasp_missed", "not_run", "not_run"]


def test_the_benchmark_cell_of_rekep_follows_its_program_content(tmp_path):
    from baselines.rekep.method import ReKepMethod
    from roboseek_ms.eval.benchmark import BenchmarkCmd, method_config

    task = "RoboSeek-DrawerPlacing-v1"
    conf = method_config(BenchmarkCmd(out=tmp_path, methods=("rekep",), tasks=(task,)), task, "rekep", "proxy-real")
    assert conf["method_files_sha256"] == ReKepMethod().config_digest(task)
    d = tmp_path / "prog"
    shutil.copytree(program_dir("drawer_placing"), d)
    assert ReKepMethod(program=d).config_digest(task) == conf["method_files_sha256"]  # by content
    (d / "stage2_subgoal_constraints.txt").write_text((d / "stage2_subgoal_constraints.txt").read_text().replace("0.15", "0.12"))
    assert ReKepMethod(program=d).config_digest(task) != conf["method_files_sha256"]
    assert ReKepMethod().config_digest("RoboSeek-ScoopCereal-v1") not in (None, conf["method_files_sha256"])
    assert ReKepMethod().config_digest("RoboSeek-Nothing-v1") is None  # no program for that task


# ---------------------------------------------------------------- Oven Placing's program
OVEN_STEPS = ["grasp_handle", "open_door", "grasp_bread", "place_bread"]


def _oven_keypoints():
    """Hand-made: the handle 3 cm in front of a door face at x = 0.62, 21 cm up; the bread on the
    table to the right; keypoint 2 the closed handle (the same first answer as 0)."""
    handle = np.array([0.59, 0.0, 0.21])
    return np.array([handle, [0.45, -0.30, 0.03], handle])


def test_the_frozen_oven_program_covers_every_step_and_its_first_subgoal_is_solved():
    from baselines.rekep.method import PROGRAM_FOR_TASK

    assert PROGRAM_FOR_TASK["RoboSeek-OvenPlacing-v1"] == "oven_placing"
    prog = load_program(program_dir("oven_placing"))
    assert len(prog.stages) == prog.meta["num_stages"] == 5
    assert [s.judged_step for s in prog.stages] == ["grasp_handle", "open_door", "grasp_bread", "place_bread",
                                                    "place_bread"]
    assert {s.judged_step for s in prog.stages} == set(OVEN_STEPS)
    assert {k["step"] for k in prog.keypoints} <= set(OVEN_STEPS)
    assert [s.grasp_keypoint for s in prog.stages] == [0, -1, 1, -1, -1]
    assert [s.release_keypoint for s in prog.stages] == [-1, 0, -1, -1, 1]
    assert "before any roboseek or" in (program_dir("oven_placing") / "README.md").read_text()
    kp = _oven_keypoints()
    # stage 1 (grasp the handle) from the TCP 25 cm away: the sub-goal solver puts the hand on it
    pr = _problem(tcp_pos=np.array([0.40, 0.0, 0.35]), keypoints=kp, movable=np.array([False, False, False]),
                  subgoal_constraints=prog.stages[0].subgoal, is_grasp_stage=True)
    res = SubgoalSolver(FreeReach(), SolverBudget(subgoal_maxfun=300, local_maxiter=60)).solve(pr)
    assert res.success, res.debug
    assert np.linalg.norm(res.pos - kp[0]) <= 1e-3


def test_the_oven_programs_door_stage_turns_the_held_handle_along_its_arc():
    prog = load_program(program_dir("oven_placing"))
    st = prog.stages[1]
    kp = _oven_keypoints()
    hinge = kp[2] + np.array([0.03, 0.0, -0.20])
    holding, on_arc = st.path
    assert holding(kp[0], kp) == 1.0  # not held yet
    prog.grasp_state["door"] = True
    assert holding(kp[0], kp) == 0.0 and on_arc(kp[0], kp) <= 0.0
    pulled = kp.copy()
    pulled[0] += [-0.10, 0.0, 0.0]  # the handle pulled straight back 10 cm: off the arc
    assert on_arc(pulled[0], pulled) > 0.0
    # the held handle (at the TCP) moved by the sub-goal solver: 0.4 rad about the hinge, on the arc
    pr = Problem(kp[0], Rotation.from_euler("y", np.pi / 2), kp, np.array([True, False, False]),
                 subgoal_constraints=st.subgoal, path_constraints=st.path)
    res = SubgoalSolver(FreeReach(), SolverBudget(subgoal_maxfun=300, local_maxiter=60)).solve(pr)
    assert res.success, res.debug
    T_new = np.eye(4)
    T_new[:3, :3], T_new[:3, 3] = res.rot.as_matrix(), res.pos
    moved = transform_keypoints(T_new, kp, pr.movable, pr.T_now)
    a0, a1 = kp[0] - hinge, moved[0] - hinge
    angle = np.arctan2(-a1[0], a1[2]) - np.arctan2(-a0[0], a0[2])  # toward the robot (-x), about y
    assert abs(angle - 0.4) < 0.01 and abs(np.linalg.norm(a1) - np.linalg.norm(a0)) < 1e-3
    assert np.allclose(moved[2], kp[2])  # the closed handle's point stays


def test_the_frozen_microwave_program_covers_every_step_and_its_first_subgoal_is_solved():
    from baselines.rekep.method import PROGRAM_FOR_TASK

    steps = ["grasp_handle", "open_door", "push_door", "grasp_onigiri", "place_onigiri"]
    assert PROGRAM_FOR_TASK["RoboSeek-MicrowavePlacing-v1"] == "microwave_placing"
    prog = load_program(program_dir("microwave_placing"))
    assert [s.judged_step for s in prog.stages] == steps
    assert {k["step"] for k in prog.keypoints} <= set(steps)
    assert [s.grasp_keypoint for s in prog.stages] == [0, -1, -1, 1, -1]
    assert "before any roboseek or" in (program_dir("microwave_placing") / "README.md").read_text()
    handle = np.array([0.37, -0.22, 0.15])  # hand-made: a bar 3 cm before a front at x = 0.40
    kp = np.array([handle, [0.52, -0.15, 0.05], [0.2, -0.35, 0.01], handle])
    pr = _problem(tcp_pos=np.array([0.20, -0.10, 0.25]), keypoints=kp, movable=np.zeros(4, bool),
                  subgoal_constraints=prog.stages[0].subgoal, is_grasp_stage=True)
    res = SubgoalSolver(FreeReach(), SolverBudget(subgoal_maxfun=300, local_maxiter=60)).solve(pr)
    assert res.success, res.debug
    assert np.linalg.norm(res.pos - kp[0]) <= 1e-3
    # the door stage: the held handle turned about the side hinge, its free edge toward the robot
    prog.grasp_state["door"] = True
    st = prog.stages[1]
    pr = Problem(handle, Rotation.from_euler("y", np.pi / 2), kp, np.array([True, False, False, False]),
                 subgoal_constraints=st.subgoal, path_constraints=st.path)
    res = SubgoalSolver(FreeReach(), SolverBudget(subgoal_maxfun=300, local_maxiter=60)).solve(pr)
    assert res.success, res.debug
    T_new = np.eye(4)
    T_new[:3, :3], T_new[:3, 3] = res.rot.as_matrix(), res.pos
    moved = transform_keypoints(T_new, kp, pr.movable, pr.T_now)[0]
    assert moved[0] < handle[0] - 0.15 and abs(moved[2] - handle[2]) < 1e-3  # toward the robot, level


# ---------------------------------------------------------------- Pour Milk's program
def test_the_frozen_pour_program_covers_every_step_tilts_the_held_cup_over_the_bowl_and_asks_for_the_lip():
    """Hand-made: the cup held from its side, its lip 3.6 cm up and 3.4 cm toward the bowl from
    the grasp point. Stage 1's sub-goal puts the hand on the cup; stage 3's (the pour) moves the
    held cup, both of its keypoints with the hand, so that the lip is over the bowl and 4 cm below
    the grasp point: a tilt past the horizontal, written as keypoint heights."""
    from types import SimpleNamespace

    from baselines.rekep.method import PROGRAM_FOR_TASK, _Trial
    from roboseek_ms.tasks.steps import TaskStep

    assert PROGRAM_FOR_TASK["RoboSeek-PourMilk-v1"] == "pour_milk"
    prog = load_program(program_dir("pour_milk"))
    assert [s.judged_step for s in prog.stages] == ["grasp_cup", "pour", "pour", "pour"]
    assert [s.grasp_keypoint for s in prog.stages] == [0, -1, -1, -1]
    assert [s.release_keypoint for s in prog.stages] == [-1] * 4  # the task ends with the cup held
    assert [(k["step"], k["object"], k.get("tool", False)) for k in prog.keypoints] == [
        ("grasp_cup", "cup", False), ("pour", "cup", True), ("pour", "bowl", False)]
    assert "before any roboseek or" in (program_dir("pour_milk") / "README.md").read_text()
    # the lip is asked of the prior as the pour's tool point (the cup's lip), as the executor asks it
    pour = TaskStep("pour", "bowl", "inside", "closed", reward=lambda e: 0, success=lambda e: 0, tool=("cup", "lip"))
    q = _Trial.query(SimpleNamespace(steps={"pour": pour}), prog.keypoints[1])
    assert (q.name, q.object, q.keypoint, q.tool) == ("pour:tool", "cup", "lip", None)
    assert _Trial.query(SimpleNamespace(steps={"pour": pour}), prog.keypoints[2]) is pour
    cup = np.array([0.475, -0.10, 0.054])
    kp = np.array([cup, cup + [0.0, 0.034, 0.036], [0.55, 0.15, 0.033]])
    budget = SolverBudget(subgoal_maxfun=300, local_maxiter=60)
    pr = _problem(tcp_pos=np.array([0.30, -0.05, 0.25]), keypoints=kp, movable=np.zeros(3, bool),
                  subgoal_constraints=prog.stages[0].subgoal, is_grasp_stage=True)
    res = SubgoalSolver(FreeReach(), budget).solve(pr)
    assert res.success, res.debug
    assert np.linalg.norm(res.pos - cup) <= 1e-3
    prog.grasp_state["cup"] = True
    z = np.array([0.475, -0.10, 0.0]) / np.linalg.norm([0.475, -0.10])  # the side grasp: approach level, x down
    side = Rotation.from_matrix(np.stack([[0.0, 0.0, -1.0], np.cross(z, [0.0, 0.0, -1.0]), z], -1))
    held = np.array([True, True, False])
    st = prog.stages[2]
    assert st.path[0](cup, kp) == 0.0  # held
    pr = Problem(cup, side, kp, held, subgoal_constraints=st.subgoal, path_constraints=st.path)
    res = SubgoalSolver(FreeReach(), budget).solve(pr)
    assert res.success, res.debug
    moved = transform_keypoints(pose(res), kp, held, pr.T_now)
    assert moved[0][2] - moved[1][2] >= 0.04 - 1e-3  # the lip below the grasp point: tilted
    assert np.linalg.norm(moved[1][:2] - kp[2][:2]) <= 0.05  # over the bowl
    assert np.allclose(moved[2], kp[2])
    upright = side.as_matrix()[:, 0] @ [0.0, 0.0, -1.0]
    assert upright > 0.99 and res.rot.as_matrix()[:, 0] @ [0.0, 0.0, -1.0] < 0.0  # the hand turned past level


def pose(res) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = res.rot.as_matrix(), res.pos
    return T


# ---------------------------------------------------------------- Barbecue's program
def test_the_frozen_barbecue_program_covers_every_step_and_strokes_the_held_bristles_along_the_food():
    """Hand-made: the brush lying on the table, its bristles 7 cm along it from the grasp; the
    food's top 10 cm up on the grill. Stage 1's sub-goal puts the hand on the handle; the stroke
    (stage 4) carries the held bristles, with the hand, to the food's far end on its top band."""
    from baselines.rekep.method import PROGRAM_FOR_TASK

    assert PROGRAM_FOR_TASK["RoboSeek-Barbecue-v1"] == "barbecue"
    prog = load_program(program_dir("barbecue"))
    assert [s.judged_step for s in prog.stages] == ["grasp_brush"] + ["brush_skewers"] * 6
    assert [s.grasp_keypoint for s in prog.stages] == [0] + [-1] * 6
    assert [(k["object"], k.get("tool", False)) for k in prog.keypoints] == [
        ("basting_brush", False), ("basting_brush", True), ("skewers", False)]
    assert "before any roboseek or" in (program_dir("barbecue") / "README.md").read_text()
    grasp = np.array([0.36, -0.34, 0.02])
    food = np.array([0.55, 0.0, 0.10])
    kp = np.array([grasp, grasp + [0.07, 0.0, -0.005], food])
    budget = SolverBudget(subgoal_maxfun=300, local_maxiter=60)
    pr = _problem(tcp_pos=np.array([0.40, -0.10, 0.30]), keypoints=kp, movable=np.zeros(3, bool),
                  subgoal_constraints=prog.stages[0].subgoal, is_grasp_stage=True)
    res = SubgoalSolver(FreeReach(), budget).solve(pr)
    assert res.success, res.debug
    assert np.linalg.norm(res.pos - grasp) <= 1e-3
    prog.grasp_state["basting_brush"] = True
    held = np.array([True, True, False])
    near = kp.copy()  # the hand moved the held brush so that its bristles are at the food's near end
    near[:2] += food + [-0.05, -0.02, 0.012] - kp[1]
    st = prog.stages[3]
    band = st.path[1]
    high = near.copy()
    high[:2, 2] += 0.02  # the held brush 2 cm higher: off the food's top band
    assert band(near[1], near) <= 0.0 < band(high[1], high)
    pr = Problem(near[0], DOWN, near, held, subgoal_constraints=st.subgoal, path_constraints=st.path)
    res = SubgoalSolver(FreeReach(), budget).solve(pr)
    assert res.success, res.debug
    moved = transform_keypoints(pose(res), near, held, pr.T_now)
    assert np.linalg.norm(moved[1] - (food + [0.05, -0.02, 0.012])) <= 1e-3
    assert np.allclose(moved[2], food)


# ---------------------------------------------------------------- Pour Food's and Drawer Pick-Out's programs
def test_the_frozen_pour_food_program_sets_the_lid_aside_and_tips_the_held_pan_over_the_plate():
    """Hand-made: the pan's handle root at (0.42, 0.05), its far rim 26 cm beyond, the lid's knob
    over the pan's middle, the plate at (0.45, -0.25). Stage 2 carries the held lid 28 cm from the
    pan's middle, away from the plate, down to 6 cm; stage 5 tips the held pan (handle and rim
    with the hand) so that the rim is over the plate and 12 cm or more below the handle."""
    from baselines.rekep.method import PROGRAM_FOR_TASK

    assert PROGRAM_FOR_TASK["RoboSeek-PourFood-v1"] == "pour_food"
    prog = load_program(program_dir("pour_food"))
    assert [s.judged_step for s in prog.stages] == ["grasp_lid", "remove_lid", "grasp_pan"] + ["pour_food"] * 3
    assert [s.grasp_keypoint for s in prog.stages] == [0, -1, 1, -1, -1, -1]
    assert [(k["object"], k.get("tool", False)) for k in prog.keypoints] == [
        ("lid", False), ("pan", False), ("pan", True), ("plate", False)]
    assert "before any roboseek or" in (program_dir("pour_food") / "README.md").read_text()
    handle, rim, plate = np.array([0.42, 0.05, 0.06]), np.array([0.68, 0.05, 0.07]), np.array([0.45, -0.25, 0.02])
    knob = np.array([0.55, 0.05, 0.12])
    kp = np.array([knob, handle, rim, plate])
    budget = SolverBudget(subgoal_maxfun=400, local_maxiter=80)
    prog.grasp_state["lid"] = True
    st = prog.stages[1]
    pr = Problem(knob, DOWN, kp, np.array([True, False, False, False]), subgoal_constraints=st.subgoal,
                 path_constraints=st.path)
    res = SubgoalSolver(FreeReach(), budget).solve(pr)
    assert res.success, res.debug
    lid = transform_keypoints(pose(res), kp, pr.movable, pr.T_now)[0]
    middle = (handle + rim) / 2
    assert abs(np.linalg.norm(lid[:2] - middle[:2]) - 0.28) < 0.01 and abs(lid[2] - 0.06) < 0.01
    assert np.linalg.norm(lid[:2] - plate[:2]) > np.linalg.norm(middle[:2] - plate[:2])  # away from the plate
    prog.grasp_state.update(lid=False, pan=True)
    held = np.array([False, True, True, False])
    over = kp.copy()  # the hand carried the held pan so that its rim is 15 cm over the plate (stage 4's end)
    over[1:3] += plate + [0.0, 0.0, 0.15] - rim
    st = prog.stages[4]
    pr = Problem(over[1], DOWN, over, held, subgoal_constraints=st.subgoal, path_constraints=st.path)
    res = SubgoalSolver(FreeReach(), budget).solve(pr)
    assert res.success, res.debug
    moved = transform_keypoints(pose(res), over, held, pr.T_now)
    assert moved[1][2] - moved[2][2] >= 0.12 - 1e-3  # tipped: the rim below the handle
    assert np.linalg.norm(moved[2][:2] - plate[:2]) <= 0.06 + 1e-3 and abs(moved[2][2] - plate[2] - 0.07) <= 0.011


def test_the_frozen_drawer_pick_out_program_pulls_the_drawer_and_lets_the_item_go_over_the_plate():
    """Hand-made: the Piper's drawer handle at x = 0.47 m, 10 cm up; the item in the drawer; the
    plate to the side. Stage 2 pulls the held handle 22 cm toward the robot; stage 5 carries the
    held item 4 cm over the plate's middle and lets it go."""
    from baselines.rekep.method import PROGRAM_FOR_TASK

    assert PROGRAM_FOR_TASK["RoboSeek-DrawerPickOut-v1"] == "drawer_pick_out"
    prog = load_program(program_dir("drawer_pick_out"))
    assert [s.judged_step for s in prog.stages] == ["grasp_handle", "open_drawer", "grasp_item", "place_item",
                                                    "place_item"]
    assert [s.grasp_keypoint for s in prog.stages] == [0, -1, 1, -1, -1]
    assert [s.release_keypoint for s in prog.stages] == [-1, 0, -1, -1, 1]
    assert "before any roboseek or" in (program_dir("drawer_pick_out") / "README.md").read_text()
    handle, item, plate = np.array([0.47, 0.0, 0.10]), np.array([0.58, 0.0, 0.12]), np.array([0.30, -0.25, 0.02])
    kp = np.array([handle, item, handle, plate])
    budget = SolverBudget(subgoal_maxfun=300, local_maxiter=60)
    prog.grasp_state["drawer"] = True
    st = prog.stages[1]
    pr = Problem(handle, Rotation.from_euler("y", np.pi / 2), kp, np.array([True, False, False, False]),
                 subgoal_constraints=st.subgoal, path_constraints=st.path)
    res = SubgoalSolver(FreeReach(), budget).solve(pr)
    assert res.success, res.debug
    moved = transform_keypoints(pose(res), kp, pr.movable, pr.T_now)[0]
    assert np.allclose(moved, handle + [-0.22, 0.0, 0.0], atol=2e-3)
    prog.grasp_state.update(drawer=False, item=True)
    st = prog.stages[4]
    pr = Problem(item + [0, 0, 0.15], DOWN, kp, np.array([False, True, False, False]),
                 subgoal_constraints=st.subgoal, path_constraints=st.path)
    res = SubgoalSolver(FreeReach(), budget).solve(pr)
    assert res.success, res.debug
    moved = transform_keypoints(pose(res), kp, pr.movable, pr.T_now)[1]
    assert np.allclose(moved, plate + [0.0, 0.0, 0.04], atol=2e-3)


# ---------------------------------------------------------------- Scoop Cereal's program
def test_the_frozen_scoop_cereal_program_tips_the_held_spoon_into_the_cereal_and_over_the_empty_bowl():
    """Hand-made: the spoon lying on the table, its grip 2.7 cm up, its bowl 9 cm on along x and
    2 cm lower; the cereal bowl's inside at (0.50, -0.12), the empty bowl's at (0.50, 0.15).
    Stage 1's sub-goal puts the hand on the grip; stage 3 carries the held spoon's bowl into the
    cereal short of the middle, tipped down; stage 7 tips it steeply over the empty bowl."""
    from baselines.rekep.method import PROGRAM_FOR_TASK

    assert PROGRAM_FOR_TASK["RoboSeek-ScoopCereal-v1"] == "scoop_cereal"
    prog = load_program(program_dir("scoop_cereal"))
    assert [s.judged_step for s in prog.stages] == ["grasp_spoon"] + ["scoop"] * 4 + ["dump"] * 3
    assert [s.grasp_keypoint for s in prog.stages] == [0] + [-1] * 7
    assert [s.release_keypoint for s in prog.stages] == [-1] * 8  # the spoon stays held
    assert [(k["object"], k.get("tool", False)) for k in prog.keypoints] == [
        ("spoon", False), ("spoon", True), ("cereal_bowl", False), ("bowl", False)]
    assert all(len(s.path) >= 1 for s in prog.stages[1:])  # every stage after the grasp keeps holding
    assert "before any roboseek or" in (program_dir("scoop_cereal") / "README.md").read_text()
    grip, cereal, target = np.array([0.36, -0.34, 0.027]), np.array([0.50, -0.12, 0.03]), np.array([0.50, 0.15, 0.03])
    kp = np.array([grip, grip + [0.09, 0.0, -0.02], cereal, target])
    budget = SolverBudget(subgoal_maxfun=400, local_maxiter=80)
    pr = _problem(tcp_pos=np.array([0.40, -0.10, 0.30]), keypoints=kp, movable=np.zeros(4, bool),
                  subgoal_constraints=prog.stages[0].subgoal, is_grasp_stage=True)
    res = SubgoalSolver(FreeReach(), budget).solve(pr)
    assert res.success, res.debug
    assert np.linalg.norm(res.pos - grip) <= 1e-3
    prog.grasp_state["spoon"] = True
    held = np.array([True, True, False, False])
    for stage, cond in ((2, lambda m: m[1][2] <= m[0][2] - 0.05 + 1e-3 and
                         np.linalg.norm(m[1] - (cereal + [-0.035, 0.0, -0.005])) <= 1e-3),
                        (6, lambda m: m[1][2] <= m[0][2] - 0.06 + 1e-3 and
                         np.linalg.norm(m[1] - (target + [0.0, 0.0, 0.06])) <= 0.011)):
        st = prog.stages[stage]
        pr = Problem(kp[0] + [0.0, 0.0, 0.12], DOWN, kp + [0.0, 0.0, 0.12] * held[:, None], held,
                     subgoal_constraints=st.subgoal, path_constraints=st.path)
        res = SubgoalSolver(FreeReach(), budget).solve(pr)
        assert res.success, (stage, res.debug)
        moved = transform_keypoints(pose(res), pr.keypoints, held, pr.T_now)
        assert cond(moved), (stage, moved)
        assert np.allclose(moved[2:], kp[2:])  # the bowls stay where they are
        level = pr.keypoints  # the spoon as it was carried, level: neither sub-goal holds there
        assert max(f(level[0], level) for f in st.subgoal) > 0.0
    prog.grasp_state["spoon"] = False  # the spoon dropped: every later stage's path constraint fails
    assert all(s.path[0](kp[0], kp) > 0.0 for s in prog.stages[1:])

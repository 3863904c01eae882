"""The IKER-style baseline (baselines/iker): its reward programs are checked, its PPO learns from
an injected keypoint reward, its machinery solves a one-step task with oracle keypoints (an upper
bound, labelled), and in proxy-real it touches the robot's view only."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from baselines.iker.program import ProgramError, load_program, program_for
from roboseek_ms.tasks.steps import TaskStep

ENV_ID = "RoboSeek-DrawerPlacing-v1"
STEP_NAMES = ["grasp_handle", "open_drawer", "grasp_banana", "place_banana", "close_drawer"]
BANANA = TaskStep("grasp_banana", "banana", "grasp", "open_then_close", reward=lambda e: 0, success=lambda e: 0,
                  orient="top_down_across")

REACH = '''
TASK = "RoboSeek-DrawerPlacing-v1"
KEYPOINTS = {"banana": "grasp_banana"}
STAGES = [{"name": "reach", "step": "grasp_banana", "gripper": "open", "observe": ["banana"], "max_steps": 60}]


def target(kp):
    return kp["banana"] + torch.tensor([0.0, 0.0, 0.10])


def reward_reach(ee_pos, ee_rot, kp, frame, gripper):
    d = torch.linalg.norm(ee_pos - target(kp), dim=-1)
    return -d + 0.5 * (1.0 - torch.tanh(d / 0.02))


def done_reach(ee_pos, ee_rot, kp, frame, gripper):
    return torch.linalg.norm(ee_pos - target(kp), dim=-1) < 0.03
'''


def _write(tmp_path: Path, text: str, name: str = "prog.py") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_the_shipped_program_covers_every_step_of_drawer_placing():
    prog = load_program(program_for(ENV_ID), STEP_NAMES, ENV_ID)
    assert {s.step for s in prog.stages} == set(STEP_NAMES)
    assert [s.name for s in prog.stages if s.end == "close"] == ["handle_grasp", "banana_grasp"]
    assert [s.name for s in prog.stages if s.end == "open"] == ["lower"]
    text = program_for(ENV_ID).read_text()
    assert "before any roboseek figure was seen" in text and "mimics the code IKER's VLM writes" in text


@pytest.mark.parametrize("edit, where", [
    (lambda t: t.replace("def done_reach", "def finished_reach"), "function 'done_reach' missing"),
    (lambda t: t.replace("return -d + 0.5 * (1.0 - torch.tanh(d / 0.02))", "return d[:, None]"),
     "function 'reward_reach' must return a [N] tensor"),
    (lambda t: t.replace("return torch.linalg.norm(ee_pos - target(kp), dim=-1) < 0.03",
                         "return torch.linalg.norm(ee_pos - target(kp), dim=-1)"), "function 'done_reach' must return a bool"),
    (lambda t: t.replace("def reward_reach(ee_pos, ee_rot, kp, frame, gripper)", "def reward_reach(ee_pos, kp)"),
     "function 'reward_reach' takes"),
    (lambda t: t.replace('kp["banana"] + ', 'kp["bananas"] + '), "function 'reward_reach' fails on a batch of 3 (KeyError"),
    (lambda t: "import os\n" + t, "may not contain 'import'"),
    (lambda t: t.replace('"step": "grasp_banana"', '"step": "peel_banana"'), "field 'step' is 'peel_banana'"),
    (lambda t: t.replace('"gripper": "open"', '"gripper": "ajar"'), "field 'gripper' is 'ajar'"),
    (lambda t: t.replace('"observe": ["banana"]', '"observe": ["cup"]'), "field 'observe'"),
])
def test_a_bad_reward_program_is_refused_naming_the_file_and_function(tmp_path, edit, where):
    path = _write(tmp_path, edit(REACH), "bad_program.py")
    with pytest.raises(ProgramError, match="bad_program.py") as e:
        load_program(path, STEP_NAMES, ENV_ID)
    assert where in str(e.value), str(e.value)


def test_a_program_for_another_task_is_refused(tmp_path):
    path = _write(tmp_path, REACH.replace('TASK = "RoboSeek-DrawerPlacing-v1"', 'TASK = "RoboSeek-PourMilk-v1"'))
    with pytest.raises(ProgramError, match="field 'TASK' is 'RoboSeek-PourMilk-v1'"):
        load_program(path, STEP_NAMES, ENV_ID)
    with pytest.raises(ProgramError, match="no reward program for task 'RoboSeek-Nothing-v1'"):
        program_for("RoboSeek-Nothing-v1")


def test_ppo_with_the_injected_program_reward_learns_a_one_step_reach_oracle_keypoints(tmp_path):
    """ORACLE keypoints (the training world's own, exact): PPO with the program's reward on the
    ee-delta action space, 65,536 env steps. Measured: done in 0 % of 256 held-out episodes before,
    91-100 % after (training seeds 0-3). At 32,768 steps the run sat on the learning curve's knee,
    and its outcome moved with the machine's floating point: 30 % on one machine, 6-12 % on the next."""
    from baselines.iker.train import TrainConfig, rollout, train_stage
    from baselines.iker.world import StageWorld

    prog = load_program(_write(tmp_path, REACH), ["grasp_banana"])
    stage = prog.stage("reach")
    cfg = TrainConfig(steps_per_stage=65_536, num_envs=64, num_steps=16)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        held_out = StageWorld(prog, stage, [BANANA], "kinova_gen3", 256, seed=1, randomize=False)
        before = float(rollout(held_out, None)["done_any"].float().mean())
        policy, stats = train_stage(StageWorld(prog, stage, [BANANA], "kinova_gen3", cfg.num_envs, seed=0), cfg)
        after = float(rollout(held_out, policy)["done_any"].float().mean())
    finally:
        torch.set_num_threads(threads)
    assert stats["env_steps"] == 65_536
    assert before == 0.0
    assert after >= 0.5, (before, after)


def test_the_ee_delta_action_moves_the_tcp_as_commanded():
    """The pd_ee_delta_pose action (TCP frame) through damped least squares: a small +z step in
    the TCP frame moves the TCP along its own z axis."""
    from baselines.iker.world import POS_STEP, ee_delta_to_joint
    from roboseek_ms.agents import agent_class
    from roboseek_ms.agents.model import robot_model

    m = robot_model("kinova_gen3")
    cls = agent_class("kinova_gen3")
    q = torch.as_tensor(cls.keyframes["rest"].qpos[:7], dtype=torch.float64)[None]
    delta = torch.as_tensor(cls.arm_delta_limit, dtype=torch.float64)
    a = torch.tensor([[0.0, 0.0, 0.2, 0.0, 0.0, 0.0]])
    arm = ee_delta_to_joint(m.chain, q, a, delta)
    t0, t1 = m.chain.forward(q), m.chain.forward(q + arm.double() * delta)
    moved = t1[0, :3, 3] - t0[0, :3, 3]
    z = t0[0, :3, 2]
    assert abs(float(moved @ z) - 0.2 * POS_STEP) < 1e-3
    assert float(torch.linalg.norm(moved - (moved @ z) * z)) < 1e-3


@pytest.mark.slow
def test_iker_grasps_the_banana_in_the_library_world_oracle_keypoints_upper_bound():
    """UPPER BOUND, ORACLE keypoints: the banana's ground-truth keypoint pose (privileged) in the
    library world; the shipped program's two banana stages trained from the rest pose (the default
    budget, 245,760 env steps each) on a workspace box around the task's banana layout; physical
    grasping. Measured: seed 0 grasps (with 98,304 steps per stage it did not)."""
    from baselines.iker.method import IKERMethod, train_program
    from baselines.iker.train import TrainConfig
    from roboseek_ms.execute.robot import robot_view
    from roboseek_ms.tasks.registry import make_task_env
    from roboseek_ms.tasks.steps import step_keypoint_pose

    env = make_task_env(ENV_ID, "kinova_gen3", "library")
    try:
        u = env.unwrapped
        step = u.step_by_name("grasp_banana")
        method = IKERMethod(progress=False)
        method.program = load_program(program_for(ENV_ID), STEP_NAMES, ENV_ID)
        cfg = TrainConfig(workspace={"top_down_across": ((0.42, -0.40, 0.0), (0.58, -0.26, 0.04))})
        weights, report = train_program(method.program, u.task_steps, "kinova_gen3", cfg,
                                        stages=["banana_pregrasp", "banana_grasp"])
        method._load(weights, "kinova_gen3")
        env.reset(seed=0)

        def oracle(robot, st, memory):  # PRIVILEGED: the env's own keypoint (the upper bound)
            return step_keypoint_pose(u, st)

        out = method.run_steps(robot_view(env, 0), [step], oracle, stages=["banana_pregrasp", "banana_grasp"])
        assert out["steps"][-1].held == [True], (out["stages"], report)
        assert bool(step.success(u)[0]), out["stages"]
    finally:
        env.close()


class _Spy:
    """Forwards to a RobotView and records what the method asked for."""

    def __init__(self, robot):
        object.__setattr__(self, "_robot", robot)
        object.__setattr__(self, "asked", set())

    def __getattr__(self, name):
        self.asked.add(name)
        return getattr(self._robot, name)


@pytest.fixture(scope="module")
def proxy_env():
    from roboseek_ms.tasks.registry import make_task_env

    env = make_task_env(ENV_ID, "kinova_gen3", "proxy-real")
    yield env
    env.close()


def _untrained(tmp_path, text):
    """The method on a test program with untrained stage weights (what the machinery does, not how
    well)."""
    from baselines.iker.method import IKERMethod
    from baselines.iker.train import StagePolicy
    from baselines.iker.world import obs_dim

    method = IKERMethod(program=_write(tmp_path, text))
    method.program = load_program(method.program_path, STEP_NAMES, ENV_ID)
    method._load({s.name: StagePolicy(obs_dim(len(s.observe))).state_dict() for s in method.program.stages},
                 "kinova_gen3")
    return method


def test_in_proxy_real_the_method_touches_the_robots_view_only(tmp_path, proxy_env):
    """A trial's machinery (perception from the camera, the stage policy, the gripper) asks the
    robot view for its public sensors and commands only (untrained weights: what it touches, not
    how well)."""
    from roboseek_ms.eval.methods import TrialHooks
    from roboseek_ms.execute.robot import robot_view, true_camera
    from roboseek_ms.perception.pointing import OraclePointer
    from roboseek_ms.tasks.steps import step_keypoint_pose

    env = proxy_env
    u = env.unwrapped
    env.reset(seed=20000)
    method = _untrained(tmp_path, REACH.replace('"max_steps": 60', '"max_steps": 15'))
    pointer = OraclePointer(lambda st, e: step_keypoint_pose(u, st)[0][e].cpu().numpy(), lambda: true_camera(env),
                            seed=20000)
    spy = _Spy(robot_view(env, 20000))
    ended = []
    out = method.run_trial(spy, [u.step_by_name("grasp_banana")], pointer,
                           TrialHooks(None, lambda st, o: ended.append(st.name)))
    public = {"camera", "command", "facts", "gripper_opening", "joint_positions", "num_envs", "tcp_pose", "time"}
    assert spy.asked <= public, spy.asked - public
    assert {"camera", "command", "tcp_pose", "joint_positions"} <= spy.asked
    assert ended == ["grasp_banana"] and "grasp_banana" in out["perceived"]


def test_a_grasp_on_nothing_is_detected_from_the_gripper_and_reissued_a_bounded_number_of_times(tmp_path, proxy_env):
    """The fingers close on nothing (a keypoint in free space): the gripper's reading says so, the
    grasp is re-issued (MAX_REISSUE times, each from a fresh look), then the trial moves on."""
    from baselines.iker.method import MAX_REISSUE
    from roboseek_ms.execute.robot import robot_view

    env = proxy_env
    u = env.unwrapped
    env.reset(seed=0)
    text = REACH.replace('"max_steps": 60}', '"max_steps": 5, "end": "close"}')
    method = _untrained(tmp_path, text)
    asked = []

    def in_the_air(robot, st, memory):
        asked.append(st.name)
        return torch.tensor([[0.45, 0.25, 0.30]]), torch.tensor([[0.0, 1.0, 0.0, 0.0]])

    out = method.run_steps(robot_view(env, 0), [u.step_by_name("grasp_banana")], in_the_air)
    assert out["reissued"] == {"grasp_banana": MAX_REISSUE}
    assert [o.held for o in out["steps"]] == [[False]] * (MAX_REISSUE + 1)
    assert asked == ["grasp_banana"] * (MAX_REISSUE + 1)
    assert sum(r.get("reissue") == "grasp not held" for r in out["stages"]) == MAX_REISSUE


def test_every_orientation_rule_has_a_training_workspace_and_a_right_handed_frame():
    """IKER's keypoint world draws each perceived keypoint from its rule's box; a task whose step
    uses a rule without one (the Piper microwave's front_across) would fail at training."""
    import torch

    from baselines.iker.world import WORKSPACE, _rule_frame
    from roboseek_ms.tasks.steps import ORIENT_RULES

    assert set(ORIENT_RULES) <= set(WORKSPACE)
    for rule in ORIENT_RULES:
        f = _rule_frame(rule, 16, torch.Generator().manual_seed(0))
        assert torch.allclose(f.transpose(-1, -2) @ f, torch.eye(3).expand(16, 3, 3), atol=1e-5)
        assert torch.allclose(torch.det(f), torch.ones(16), atol=1e-5)
    for rule in ("front_across", "side"):
        across = _rule_frame(rule, 16, torch.Generator().manual_seed(0))
        assert across[..., 2, 1].abs().max() < 1e-6  # the fingers close level
        assert (across[..., 2, 2].abs() < 1e-6).all()  # the approach is horizontal


# ---------------------------------------------------------------- Oven Placing's program
OVEN = "RoboSeek-OvenPlacing-v1"
OVEN_STEPS = ["grasp_handle", "open_door", "grasp_bread", "place_bread"]


def test_the_shipped_program_covers_every_step_of_oven_placing():
    prog = load_program(program_for(OVEN), OVEN_STEPS, OVEN)
    assert {s.step for s in prog.stages} == set(OVEN_STEPS)
    assert set(prog.keypoints.values()) <= set(OVEN_STEPS)
    assert [s.name for s in prog.stages if s.end == "close"] == ["handle_grasp", "bread_grasp"]
    assert [s.name for s in prog.stages if s.end == "open"] == ["insert"]
    assert [s.gripper for s in prog.stages_of("open_door")] == ["closed"]
    text = program_for(OVEN).read_text()
    assert "before any roboseek figure was seen" in text and "mimics the code IKER's VLM writes" in text


def test_a_bad_oven_program_is_refused_naming_the_file_and_function(tmp_path):
    text = program_for(OVEN).read_text()
    path = _write(tmp_path, text.replace("def done_insert(", "def done_inserted("), "bad_oven.py")
    with pytest.raises(ProgramError, match="bad_oven.py: function 'done_insert' missing"):
        load_program(path, OVEN_STEPS, OVEN)
    path = _write(tmp_path, text.replace('"observe": ["handle", "handle_open"]', '"observe": ["hinge"]'), "bad_oven.py")
    with pytest.raises(ProgramError, match=r"bad_oven.py: STAGES\[2\] \('pull_along_arc'\): field 'observe'"):
        load_program(path, OVEN_STEPS, OVEN)


def _turn_about_y(v, angle):
    """``v`` turned by ``angle`` about -y: +z toward -x (the oven door's top toward the robot)."""
    c, s = torch.cos(torch.tensor(angle)), torch.sin(torch.tensor(angle))
    r = torch.tensor([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])
    return v @ r.T


def test_the_oven_pull_reward_follows_the_handle_along_the_doors_arc():
    """Hand-made: a handle 21 cm up facing the robot, its frame pitched 0.52 rad down (as
    perception gives it), the opened handle 0.4 rad along the arc about a hinge 20 cm below and 3 cm
    behind it. The reward rises along the arc to the opened handle, the stage is done there and not
    half way, and a hand on the straight chord scores below the arc at the same turn."""
    from baselines.iker.world import tilted

    prog = load_program(program_for(OVEN), OVEN_STEPS, OVEN)
    st = prog.stage("pull_along_arc")
    level = torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # columns x (0,1,0), y up, z (1,0,0)
    f0 = tilted(level[None], "front", 0.52)
    handle = torch.tensor([[0.59, 0.0, 0.21]])
    hinge = handle + torch.tensor([[0.03, 0.0, -0.20]])

    def at(angle):
        return hinge + _turn_about_y(handle - hinge, angle), _turn_about_y(f0[0].T, angle).T[None]

    kp = {"handle": handle, "handle_open": at(0.4)[0], "bread": torch.zeros(1, 3)}
    frame = {"handle": f0, "handle_open": at(0.4)[1], "bread": torch.eye(3)[None]}
    closed = torch.zeros(1)
    rewards = [float(st.reward(*at(a), kp, frame, closed)) for a in (0.0, 0.1, 0.2, 0.3, 0.4)]
    assert rewards == sorted(rewards) and rewards[-1] - rewards[0] > 0.05, rewards
    assert bool(st.done(*at(0.4), kp, frame, closed)) and not bool(st.done(*at(0.2), kp, frame, closed))
    # a drawer's straight pull, 6 cm back level, turns the hand 0.27 rad about the hinge but leaves
    # the arc by 1.7 cm: below the arc's point at the same turn
    straight = handle + torch.tensor([[-0.06, 0.0, 0.0]])
    turn = float(torch.atan2(torch.tensor(0.09), torch.tensor(0.20)) - torch.atan2(torch.tensor(0.03), torch.tensor(0.20)))
    p_arc, r_arc = at(turn)
    assert float(st.reward(straight, r_arc, kp, frame, closed)) < float(st.reward(p_arc, r_arc, kp, frame, closed)) - 0.02
    assert not bool(st.done(straight + torch.tensor([[-0.08, 0.0, -0.03]]), r_arc, kp, frame, closed))


def test_a_tilted_training_frame_is_perceptions_pitched_frame():
    import numpy as np
    from scipy.spatial.transform import Rotation

    from baselines.iker.world import tilted
    from roboseek_ms.perception.geometry import pitched

    level = torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    x, y, z, w = Rotation.from_matrix(level.numpy()).as_quat()
    qw, qx, qy, qz = pitched(np.array([w, x, y, z]), 0.52)
    want = Rotation.from_quat([qx, qy, qz, qw]).as_matrix()
    got = tilted(level[None], "front", 0.52)[0].numpy()
    assert np.allclose(got, want, atol=1e-5)
    assert got[2, 2] < -0.45  # the approach pitched down
    assert torch.equal(tilted(level[None], "front", 0.0), level[None])  # untilted steps untouched (the drawer)


def test_the_benchmark_cell_of_iker_follows_its_program_content(tmp_path):
    from baselines.iker.method import IKERMethod
    from roboseek_ms.eval.benchmark import BenchmarkCmd, method_config

    conf = method_config(BenchmarkCmd(out=tmp_path, methods=("iker",), tasks=(OVEN,)), OVEN, "iker", "proxy-real")
    assert conf["method_files_sha256"] == IKERMethod().config_digest(OVEN)
    copy = _write(tmp_path, program_for(OVEN).read_text(), "oven.py")
    assert IKERMethod(program=copy).config_digest(OVEN) == conf["method_files_sha256"]  # by content
    _write(tmp_path, copy.read_text().replace("LEAN = 0.8", "LEAN = 0.9"), "oven.py")
    assert IKERMethod(program=copy).config_digest(OVEN) != conf["method_files_sha256"]
    assert IKERMethod().config_digest(ENV_ID) not in (None, conf["method_files_sha256"])
    assert IKERMethod().config_digest("RoboSeek-Nothing-v1") is None


# ---------------------------------------------------------------- Pour Milk's program
POUR = "RoboSeek-PourMilk-v1"
POUR_STEPS = [TaskStep("grasp_cup", "cup", "side_grasp", "open_then_close", orient="side", reward=lambda e: 0,
                       success=lambda e: 0),
              TaskStep("pour", "bowl", "inside", "closed", tool=("cup", "lip"), reward=lambda e: 0, success=lambda e: 0)]


def _program_names(path):
    ns = {"torch": torch}
    exec(compile(path.read_text(), str(path), "exec"), ns)  # noqa: S102 (the shipped program, for its helpers)
    return ns


def _pour_scene(b=1, seed=0):
    from baselines.iker.world import TASK_WORKSPACE, sample_scene

    prog = load_program(program_for(POUR), [s.name for s in POUR_STEPS], POUR)
    return prog, *sample_scene(prog, POUR_STEPS, b, torch.Generator().manual_seed(seed), TASK_WORKSPACE[POUR])


def test_the_shipped_program_covers_every_step_of_pour_milk_and_its_tilt_follows_the_lip():
    """The pour's tilt stage: along the turn of the held cup about its lip toward the bowl (the
    hand on the lip's circle, turned with it) the reward rises, the stage is done at the program's
    angle and not half way, and a cup tipped sideways at the same angle scores below it."""
    prog, kp, frame = _pour_scene()
    assert {s.step for s in prog.stages} == {"grasp_cup", "pour"}
    assert [s.name for s in prog.stages if s.end == "close"] == ["cup_grasp"]
    assert all(s.gripper == "closed" and s.end is None for s in prog.stages_of("pour"))
    text = program_for(POUR).read_text()
    assert "before any roboseek figure was seen" in text and "mimics the code IKER's VLM writes" in text
    ns = _program_names(program_for(POUR))
    st = prog.stage("tilt")
    axis, r0 = ns["tilt_axis"](kp), frame["cup"]

    def at(angle, about=axis):
        a = torch.tensor([float(angle)])
        rot = torch.stack([ns["turned_about"](r0[..., :, i], about, a) for i in range(3)], -1)
        p = ns["lip_pivot"](kp)
        return p + ns["turned_about"](ns["tilt_start"](kp) - p, about, a), rot

    closed = torch.zeros(1)
    assert bool(prog.stage("over_bowl").done(*at(0.0), kp, frame, closed))  # the tilt starts where over_bowl ends
    angles = [0.0, 0.5, 1.0, 1.5, ns["POUR_ANGLE"]]
    rewards = [float(st.reward(*at(a), kp, frame, closed)) for a in angles]
    assert rewards == sorted(rewards) and rewards[-1] - rewards[0] > 0.5, rewards
    assert bool(st.done(*at(angles[-1]), kp, frame, closed)) and not bool(st.done(*at(1.0), kp, frame, closed))
    sideways = torch.linalg.cross(axis, torch.tensor([[0.0, 0.0, 1.0]]), dim=-1)  # tipped along the cup -> bowl line
    assert float(st.reward(*at(1.5, sideways), kp, frame, closed)) < rewards[3]
    assert not bool(prog.stage("hold").done(*at(angles[-1]), kp, frame, closed))  # held for its whole budget


def test_the_pour_training_scenes_put_the_bowl_beside_the_cup_and_the_tilt_within_the_arms_reach():
    """IKER's keypoint world for Pour Milk (its layout boxes): the bowl beside the cup, never under
    it, and the hand's pose at the end of the tilt reached by the Gen3's IK in every drawn scene."""
    from baselines.iker.world import ik_starts
    from roboseek_ms.agents import agent_class
    from roboseek_ms.agents.model import robot_model

    prog, kp, frame = _pour_scene(b=24, seed=3)
    apart = torch.linalg.norm((kp["bowl"] - kp["cup"])[:, :2], dim=-1)
    assert apart.min() > 0.12, apart.min()  # a cup 7 cm and a bowl about 15 cm across
    ns = _program_names(program_for(POUR))
    a = torch.full((24,), ns["POUR_ANGLE"])
    axis = ns["tilt_axis"](kp)
    rot = torch.stack([ns["turned_about"](frame["cup"][..., :, i], axis, a) for i in range(3)], -1)
    pos = ns["on_circle"](kp, a)
    model = robot_model("kinova_gen3")
    rest = torch.as_tensor(agent_class("kinova_gen3").keyframes["rest"].qpos[: model.chain.dof], dtype=torch.float32)
    q = ik_starts(model.chain, model.lower, model.upper, rest, pos, rot, iters=400)
    t = model.chain.forward(q.double())
    assert (torch.linalg.norm(t[:, :3, 3].float() - pos, dim=-1) < 0.01).all()
    cos = ((t[:, :3, :3].float() * rot).sum((-1, -2)) - 1) / 2
    assert (cos > math.cos(0.1)).all(), cos


# ---------------------------------------------------------------- Microwave Placing's program (Piper)
MICROWAVE = "RoboSeek-MicrowavePlacing-v1"
MICROWAVE_STEPS = ["grasp_handle", "open_door", "push_door", "grasp_onigiri", "place_onigiri"]


def test_the_shipped_program_covers_every_step_of_microwave_placing_and_pulls_along_the_side_hinges_arc(tmp_path):
    prog = load_program(program_for(MICROWAVE), MICROWAVE_STEPS, MICROWAVE)
    assert [s.step for s in prog.stages if s.name in ("pull_along_arc", "push")] == ["open_door", "push_door"]
    assert {s.step for s in prog.stages} == set(MICROWAVE_STEPS)
    assert [s.name for s in prog.stages if s.end == "close"] == ["handle_grasp", "onigiri_grasp"]
    assert [s.name for s in prog.stages if s.end == "open"] == ["lower"]
    assert "before any roboseek figure was seen" in program_for(MICROWAVE).read_text()
    ns = _program_names(program_for(MICROWAVE))
    # hand-made: the closed door faces the robot (-x), the vertical bar at (0.37, -0.22, 0.15), the
    # hinge 29 cm to its left (+y) and 3 cm behind; the opened handle 0.75 rad along the arc
    f0 = torch.stack([torch.tensor([0.0, 0.0, -1.0]), torch.tensor([0.0, 1.0, 0.0]), torch.tensor([1.0, 0.0, 0.0])], -1)[None]
    handle = torch.tensor([[0.37, -0.22, 0.15]])
    hinge = handle + torch.tensor([[0.03, 0.29, 0.0]])

    def at(angle):  # about -z: the free edge toward the robot
        c, s = math.cos(angle), math.sin(angle)
        r = torch.tensor([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
        return hinge + (handle - hinge) @ r.T, (r @ f0[0])[None]

    kp = {"handle": handle, "handle_open": at(0.75)[0], "push_end": torch.zeros(1, 3), "onigiri": torch.zeros(1, 3),
          "plate": torch.zeros(1, 3)}
    frame = {k: f0 for k in kp}
    assert torch.allclose(ns["hinge"](kp, frame), hinge)
    st, closed = prog.stage("pull_along_arc"), torch.zeros(1)
    rewards = [float(st.reward(*at(a), kp, frame, closed)) for a in (0.0, 0.2, 0.4, 0.6, 0.75)]
    assert rewards == sorted(rewards) and rewards[-1] - rewards[0] > 0.1, rewards
    assert bool(st.done(*at(0.75), kp, frame, closed)) and not bool(st.done(*at(0.4), kp, frame, closed))
    straight = (handle + torch.tensor([[-0.12, 0.0, 0.0]]), f0)  # pulled straight back: off the arc
    assert float(st.reward(*straight, kp, frame, closed)) < float(st.reward(*at(0.4), kp, frame, closed))
    # round the free edge: out on the robot's side of the opened door, then behind it
    out, inner = ns["edge_point"](kp, frame, ns["EDGE_OUT"]), ns["edge_point"](kp, frame, -ns["EDGE_IN"])
    door = ns["door_dir"](kp, frame)
    normal = torch.linalg.cross(door, torch.tensor([[0.0, 0.0, 1.0]]), dim=-1)
    assert float(((out - hinge) * normal).sum()) > 0 > float(((inner - hinge) * normal).sum())
    assert float(((out - hinge) * door).sum()) > ns["DOOR_WIDTH"]  # past the free edge
    bad = _write(tmp_path, program_for(MICROWAVE).read_text().replace("def done_push(", "def done_pushed("), "bad_mw.py")
    with pytest.raises(ProgramError, match="bad_mw.py: function 'done_push' missing"):
        load_program(bad, MICROWAVE_STEPS, MICROWAVE)


def test_the_policy_input_is_as_wide_as_the_robots_arm():
    """The Piper's 6 joints, not the Gen3's 7: IKER's policies for the Piper had been built one
    input too wide and its training stopped at the first step (Microwave Placing)."""
    from baselines.iker.world import obs_dim, observation

    for dof in (6, 7):
        rot = torch.eye(3).expand(2, 3, 3)
        obs = observation(torch.zeros(2, dof), torch.zeros(2, 3), rot, [torch.zeros(2, 3)], [rot], torch.ones(2),
                          torch.zeros(dof), torch.ones(dof))
        assert obs.shape == (2, obs_dim(1, dof))
    assert obs_dim(1, 6) != obs_dim(1, 7)


# ---------------------------------------------------------------- the four later programs
def _steps(*rows):
    return [TaskStep(name, "x", "k", grip, reward=lambda e: 0, success=lambda e: 0, orient=orient, frame=frame,
                     offset=offset, tilt=tilt) for name, grip, orient, frame, offset, tilt in rows]


def _later_steps(env_id):
    """The step tables (names, gripper modes, perception rules, nominal offsets) of the tasks'
    modules, without building an env."""
    if env_id == "RoboSeek-PourFood-v1":
        from roboseek_ms.tasks.kinova_gen3.pour_food import LID_OFFSET
        return _steps(("grasp_lid", "open_then_close", "down", None, None, 0.0),
                      ("remove_lid", "release", "down", "grasp_lid", LID_OFFSET, 0.0),
                      ("grasp_pan", "open_then_close", "top_down_across", None, None, 0.0),
                      ("pour_food", "closed", "down", None, None, 0.0))
    if env_id == "RoboSeek-Barbecue-v1":
        return _steps(("grasp_brush", "open_then_close", "top_down_across", None, None, 0.0),
                      ("brush_skewers", "closed", "down", None, None, 0.0))
    if env_id == "RoboSeek-DrawerPickOut-v1":
        from roboseek_ms.tasks.piper.drawer_pick_out import HANDLE_TILT, IDENTITY, pull_offset
        return _steps(("grasp_handle", "open_then_close", "front", None, None, HANDLE_TILT),
                      ("open_drawer", "closed", "down", "grasp_handle", (pull_offset(0.22), IDENTITY), 0.0),
                      ("grasp_item", "open_then_close", "top_down_across", None, None, 0.0),
                      ("place_item", "release", "down", None, None, 0.0))
    return _steps(("grasp_spoon", "open_then_close", "top_down_across", None, None, 0.0),
                  ("scoop", "closed", "down", None, None, 0.0), ("dump", "closed", "down", None, None, 0.0))


def _later_scene(env_id, b=1, seed=0):
    from baselines.iker.world import TASK_WORKSPACE, sample_scene

    steps = _later_steps(env_id)
    prog = load_program(program_for(env_id), [s.name for s in steps], env_id)
    return prog, steps, *sample_scene(prog, steps, b, torch.Generator().manual_seed(seed), TASK_WORKSPACE[env_id])


@pytest.mark.parametrize("env_id, closes, opens", [
    ("RoboSeek-PourFood-v1", ["lid_grasp", "pan_grasp"], ["lid_lower"]),
    ("RoboSeek-Barbecue-v1", ["brush_grasp"], []),
    ("RoboSeek-DrawerPickOut-v1", ["handle_grasp", "banana_grasp"], ["lower"]),
    ("RoboSeek-ScoopCereal-v1", ["spoon_grasp"], []),
])
def test_the_later_shipped_programs_cover_every_step_of_their_tasks(tmp_path, env_id, closes, opens):
    steps = [s.name for s in _later_steps(env_id)]
    prog = load_program(program_for(env_id), steps, env_id)
    assert {s.step for s in prog.stages} == set(steps)
    assert set(prog.keypoints.values()) == set(steps)  # every step's keypoint is looked at
    assert [s.name for s in prog.stages if s.end == "close"] == closes
    assert [s.name for s in prog.stages if s.end == "open"] == opens
    text = program_for(env_id).read_text()
    assert "before any roboseek figure was seen" in text and "mimics the code IKER's VLM writes" in text
    last = prog.stages[-1].name
    bad = _write(tmp_path, text.replace(f"def done_{last}(", f"def done_{last}_x("), "bad.py")
    with pytest.raises(ProgramError, match=f"bad.py: function 'done_{last}' missing"):
        load_program(bad, steps, env_id)


def test_the_pour_food_tip_turns_the_pan_about_the_hand_its_far_side_down_over_the_plate():
    env_id = "RoboSeek-PourFood-v1"
    prog, _, kp, frame = _later_scene(env_id)
    ns = _program_names(program_for(env_id))
    st, closed = prog.stage("tip"), torch.zeros(1)
    start = ns["pour_start"](kp)

    def at(a, axis=None):
        rot = ns["pour_rot"](kp, torch.tensor([float(a)]))
        if axis is not None:  # the same angle about another axis
            level = ns["pour_rot"](kp, torch.zeros(1))
            rot = torch.stack([ns["turned_about"](level[..., :, i], axis, torch.tensor([float(a)])) for i in range(3)], -1)
        return start, rot

    assert bool(prog.stage("to_pour").done(*at(0.0), kp, frame, closed))  # the tip starts where to_pour ends
    angles = [0.0, 0.3, 0.6, 0.9, ns["POUR_ANGLE"]]
    rewards = [float(st.reward(*at(a), kp, frame, closed)) for a in angles]
    assert rewards == sorted(rewards) and rewards[-1] - rewards[0] > 0.5, rewards
    assert bool(st.done(*at(angles[-1]), kp, frame, closed)) and not bool(st.done(*at(0.6), kp, frame, closed))
    sideways = ns["heading"](kp)  # rolled about the handle instead of tipped forward
    assert float(st.reward(*at(0.9, sideways), kp, frame, closed)) < rewards[3]
    p, r = at(angles[-1])
    rim = p + ns["RIM"] * r[..., :, 0]
    assert torch.linalg.norm((rim - kp["plate"])[:, :2]) < 0.01  # the far rim over the plate, above it
    assert 0.03 < float(rim[0, 2] - kp["plate"][0, 2]) < 0.08
    assert not bool(prog.stage("hold").done(*at(angles[-1]), kp, frame, closed))


def test_the_barbecue_passes_stroke_the_bristles_along_the_sticks_just_over_the_food():
    env_id = "RoboSeek-Barbecue-v1"
    prog, _, kp, frame = _later_scene(env_id)
    ns = _program_names(program_for(env_id))
    rot = frame["food"]  # pointing down, the TCP's x along the sticks
    off = rot[0] @ torch.tensor(ns["BRISTLES"])
    closed = torch.zeros(1)
    lines = []
    for k in range(4):
        start, end = ns["pass_ends"](kp, frame, k)
        lines.append(float((start - kp["food"])[0, 1]))
        st = prog.stage(f"pass_{k + 1}")
        ts = [0.0, 0.25, 0.5, 0.75, 1.0]
        rewards = [float(st.reward(start + t * (end - start) - off, rot, kp, frame, closed)) for t in ts]
        assert rewards == sorted(rewards) and rewards[-1] - rewards[0] > 0.08, (k, rewards)
        assert bool(st.done(end - off, rot, kp, frame, closed)) and not bool(st.done(start - off, rot, kp, frame, closed))
        mid = start + 0.5 * (end - start) - off
        high = mid + torch.tensor([0.0, 0.0, 0.02])  # 2 cm higher: oils nothing
        assert float(st.reward(high, rot, kp, frame, closed)) < rewards[2]
        # the bristles' face hovers a few millimetres over the food's top
        assert 0.008 < float((start - kp["food"])[0, 2]) < 0.015
        assert abs(float(((end - start)[0, 0]))) == pytest.approx(2 * ns["HALF_STROKE"], abs=1e-4)
    assert sorted(lines) == pytest.approx(list(ns["PASSES"]), abs=1e-4)
    ends = [ns["pass_ends"](kp, frame, k) for k in range(4)]
    assert all(float((e - s)[0, 0]) * (-1) ** k > 0 for k, (s, e) in enumerate(ends))  # back and forth


def test_the_piper_item_grasp_leans_away_from_the_base_in_the_half_turn_it_reaches():
    env_id = "RoboSeek-DrawerPickOut-v1"
    prog, _, kp, frame = _later_scene(env_id, b=8, seed=2)
    ns = _program_names(program_for(env_id))
    want = ns["banana_rot"](kp, frame)
    up = torch.tensor([0.0, 0.0, 1.0])
    z = want[..., :, 2]
    assert torch.allclose(torch.acos((-z * up).sum(-1)), torch.full((8,), ns["LEAN"]), atol=1e-4)
    assert ((z[:, :2] * kp["banana"][:, :2]).sum(-1) > 0).all()  # away from the robot's base
    assert torch.allclose(torch.det(want), torch.ones(8), atol=1e-5)
    st, opened = prog.stage("banana_grasp"), torch.ones(8)
    p = ns["banana_grasp_point"](kp, frame)
    assert prog.stage("banana_grasp").done(p, want, kp, frame, opened).all()
    turned = want.clone()
    turned[..., :, 0:2] = -turned[..., :, 0:2]  # the other half-turn about the approach
    assert (st.reward(p, turned, kp, frame, opened) < st.reward(p, want, kp, frame, opened)).all()
    # the pull: along the line from the closed to the opened handle, not off it
    pull, closed = prog.stage("pull"), torch.zeros(8)
    h0, h1, f = kp["handle"], kp["handle_open"], frame["handle"]
    rewards = [pull.reward(h0 + t * (h1 - h0), f, kp, frame, closed) for t in (0.0, 0.5, 1.0)]
    assert (rewards[0] < rewards[1]).all() and (rewards[1] < rewards[2]).all()
    side = h0 + 0.5 * (h1 - h0) + torch.tensor([0.0, 0.05, 0.0])
    assert (pull.reward(side, f, kp, frame, closed) < rewards[1]).all()


def test_the_scoop_dips_the_spoon_in_front_of_the_bowls_middle_and_the_dump_rolls_it_over_the_target():
    env_id = "RoboSeek-ScoopCereal-v1"
    prog, _, kp, frame = _later_scene(env_id)
    ns = _program_names(program_for(env_id))
    h = ns["heading"](kp)
    entry, end = ns["entry"](kp), ns["drag_end"](kp)
    assert float(((kp["cereal"] - entry) * h).sum()) == pytest.approx(ns["SCOOP_BACK"], abs=1e-4)  # short of the middle
    assert float(((end - entry) * h).sum()) > 0.05  # the drag goes on, away from the robot
    floor = float(kp["cereal"][0, 2]) - ns["INSIDE_OVER_FLOOR"]
    assert float(entry[0, 2]) > floor and float(end[0, 2]) > floor  # the spoon's bowl stays over the floor
    spoon = torch.tensor(ns["SPOON"])

    def tcp_for(point, rot):
        return point - rot[0] @ spoon, rot

    dip = prog.stage("dip")
    closed = torch.zeros(1)
    assert bool(dip.done(*tcp_for(entry, ns["hand_rot"](kp, ns["DIP"])), kp, frame, closed))
    assert not bool(dip.done(*tcp_for(entry, ns["hand_rot"](kp, 0.0)), kp, frame, closed))  # level is no dip
    roll, point = prog.stage("roll"), ns["dump_point"](kp)
    angles = [0.0, 0.4, 0.8, 1.2, ns["DUMP_ROLL"]]
    rewards = [float(roll.reward(*tcp_for(point, ns["hand_rot"](kp, ns["LIFT_TILT"], torch.tensor([a]))),
                                 kp, frame, closed)) for a in angles]
    assert rewards == sorted(rewards) and rewards[-1] - rewards[0] > 0.5, rewards
    rolled = tcp_for(point, ns["hand_rot"](kp, ns["LIFT_TILT"], torch.tensor([angles[-1]])))
    assert bool(roll.done(*rolled, kp, frame, closed))
    half = tcp_for(point, ns["hand_rot"](kp, ns["LIFT_TILT"], torch.tensor([0.8])))
    assert not bool(roll.done(*half, kp, frame, closed))
    assert not bool(prog.stage("hold").done(*rolled, kp, frame, closed))
    assert bool(prog.stage("lower").done(*tcp_for(point, ns["hand_rot"](kp, ns["LIFT_TILT"])), kp, frame, closed))


def test_the_later_training_scenes_lay_keypoints_apart_and_put_the_tool_motions_within_reach():
    """IKER's keypoint world for the four later tasks: a box per step where two perceived
    keypoints share a rule (the bowls, the knob and the plate), the Piper's banana along the drawer;
    the pan's tip, the spoon's dip and roll, the bristles' stroke and the leaning banana grasp
    reached by the robot's IK in drawn scenes."""
    from baselines.iker.world import ik_starts
    from roboseek_ms.agents import agent_class
    from roboseek_ms.agents.model import robot_model

    b = 12
    poses = {}
    _, _, kp, frame = _later_scene("RoboSeek-ScoopCereal-v1", b, seed=4)
    assert (torch.linalg.norm((kp["target"] - kp["cereal"])[:, :2], dim=-1) > 0.17).all()  # bowls 17 cm across
    ns = _program_names(program_for("RoboSeek-ScoopCereal-v1"))
    spoon = torch.tensor(ns["SPOON"])
    for name, point, rot in (("dip", ns["entry"](kp), ns["hand_rot"](kp, ns["DIP"])),
                             ("roll", ns["dump_point"](kp),
                              ns["hand_rot"](kp, ns["LIFT_TILT"], torch.full((b,), ns["DUMP_ROLL"])))):
        poses[name] = ("kinova_gen3", point - (rot @ spoon), rot)
    _, _, kp, frame = _later_scene("RoboSeek-PourFood-v1", b, seed=4)
    assert (torch.linalg.norm((kp["plate"] - kp["knob"])[:, :2], dim=-1) > 0.2).all()
    ns = _program_names(program_for("RoboSeek-PourFood-v1"))
    poses["tip"] = ("kinova_gen3", ns["pour_start"](kp), ns["pour_rot"](kp, torch.full((b,), ns["POUR_ANGLE"])))
    _, _, kp, frame = _later_scene("RoboSeek-Barbecue-v1", b, seed=4)
    ns = _program_names(program_for("RoboSeek-Barbecue-v1"))
    end = ns["pass_ends"](kp, frame, 0)[1]
    poses["stroke"] = ("kinova_gen3", end - (frame["food"] @ torch.tensor(ns["BRISTLES"])), frame["food"])
    _, _, kp, frame = _later_scene("RoboSeek-DrawerPickOut-v1", b, seed=4)
    along = frame["banana"][..., :, 0]
    assert (along[:, 0].abs() > math.cos(0.3)).all()  # the banana lies along the drawer
    ns = _program_names(program_for("RoboSeek-DrawerPickOut-v1"))
    poses["banana"] = ("piper", ns["banana_grasp_point"](kp, frame), ns["banana_rot"](kp, frame))
    for name, (uid, pos, rot) in poses.items():
        model = robot_model(uid)
        rest = torch.as_tensor(agent_class(uid).keyframes["rest"].qpos[: model.chain.dof], dtype=torch.float32)
        q = ik_starts(model.chain, model.lower, model.upper, rest, pos, rot, iters=400)
        t = model.chain.forward(q.double())
        err = torch.linalg.norm(t[:, :3, 3].float() - pos, dim=-1)
        cos = ((t[:, :3, :3].float() * rot).sum((-1, -2)) - 1) / 2
        assert (err < 0.01).all() and (cos > math.cos(0.1)).all(), (name, err, cos)


def test_a_steps_own_box_and_a_yaw_range_shape_its_training_keypoints():
    from baselines.iker.world import sample_scene

    steps = _later_steps("RoboSeek-ScoopCereal-v1")
    prog = load_program(program_for("RoboSeek-ScoopCereal-v1"), [s.name for s in steps], "RoboSeek-ScoopCereal-v1")
    boxes = {"down": ((0.3, 0.3, 0.0), (0.3, 0.3, 0.0)), "dump": ((0.6, -0.2, 0.1), (0.6, -0.2, 0.1)),
             "top_down_across": ((0.4, 0.0, 0.0), (0.4, 0.0, 0.0), 0.0)}
    kp, frame = sample_scene(prog, steps, 6, torch.Generator().manual_seed(0), boxes)
    assert torch.allclose(kp["cereal"], torch.tensor([0.3, 0.3, 0.0]).expand(6, 3))  # the rule's box
    assert torch.allclose(kp["target"], torch.tensor([0.6, -0.2, 0.1]).expand(6, 3))  # the step's own
    assert torch.allclose(frame["spoon"][..., :, 0], torch.tensor([1.0, 0.0, 0.0]).expand(6, 3), atol=1e-6)

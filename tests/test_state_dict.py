"""ManiSkill's state-dict convention on RoboSeek-Reach-v1: ``set_state_dict(get_state_dict())``
restores everything the observation and reward read, including the task's own state (the last two
actions) that lives outside the simulator; and ``roboseek replay``, ManiSkill's trajectory replay
with the project's envs registered, reproduces a RecordEpisode trajectory by env states."""

import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from mani_skill.utils import common

import roboseek_ms  # noqa: F401
from roboseek_ms.agents import ROBOT_UIDS

# terms of info that read the task's state (the last two actions) besides the simulator's
TASK_TERMS = ("reward/action_l2", "reward/action_rate", "reward/dist", "reward/ori_err", "success")


def make(uid, **kw):
    kw.setdefault("obs_mode", "state_dict")
    return gym.make("RoboSeek-Reach-v1", robot_uids=uid, **kw)


def leaves(tree, prefix=""):
    if isinstance(tree, dict):
        out = {}
        for k, v in tree.items():
            out.update(leaves(v, f"{prefix}{k}/"))
        return out
    return {prefix.rstrip("/"): torch.as_tensor(np.asarray(common.to_numpy(tree))).clone()}


def assert_same(a, b, what):
    la, lb = leaves(a), leaves(b)
    assert la.keys() == lb.keys(), (what, sorted(la.keys() ^ lb.keys()))
    for k in la:
        assert torch.allclose(la[k].float(), lb[k].float(), atol=1e-5), (what, k, la[k], lb[k])


def random_actions(env, rng, n):
    low, high = env.action_space.low, env.action_space.high
    return [rng.uniform(low, high).astype(np.float32) for _ in range(n)]


def unbatched_numpy(state):
    """What ManiSkill's trajectory tools hand ``set_state_dict`` for one step of a single-env
    trajectory (``trajectory_utils.index_dict`` of the h5 data): numpy leaves of shape [D]."""
    if isinstance(state, dict):
        return {k: unbatched_numpy(v) for k, v in state.items()}
    return common.to_numpy(state)[0]


@pytest.mark.parametrize("uid", ROBOT_UIDS)
def test_set_state_dict_restores_observation_and_task_state(uid):
    env = make(uid, robot_init_qpos_noise=0.0)
    try:
        u = env.unwrapped
        rng = np.random.default_rng(1)
        env.reset(seed=11)
        for a in random_actions(env, rng, 5):
            obs, *_, info = env.step(a)
        state = u.get_state_dict()
        assert "task" in state, sorted(state)
        # the flat vector and the trajectory tools' batching take the task state too
        flat = common.flatten_state_dict(state, use_torch=True)
        assert flat.shape[-1] == sum(v.shape[-1] for v in leaves(state).values())
        saved_obs, saved_info = common.to_cpu_tensor(obs), {k: info[k].clone() for k in TASK_TERMS}
        after = random_actions(env, rng, 6)
        led_to = [common.to_cpu_tensor(env.step(a)[0]) for a in after[:3]]
        # a new episode moves the keypoint and zeroes the actions
        env.reset(seed=12)
        for a in after[3:]:
            env.step(a)
        for restore in (state, unbatched_numpy(state)):
            u.set_state_dict(restore)
            assert_same(u.get_obs(), saved_obs, "observation")
            info = u.get_info()
            assert_same({k: info[k] for k in TASK_TERMS}, saved_info, "info")
        # from the restored state the same actions lead where they led the first time
        u.set_state_dict(state)
        for a, o in zip(after[:3], led_to):
            assert_same(env.step(a)[0], o, "observation after a step from the restored state")
    finally:
        env.close()


ROBOSEEK = [sys.executable, "-m", "roboseek_ms.cli"]
# the checkout under test first on the subprocess's path (it may not be the installed one)
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join(
    [str(Path(roboseek_ms.__file__).resolve().parents[1])] + [p for p in [os.environ.get("PYTHONPATH")] if p])}


def record(out_dir, seeds, steps=15):
    """Episodes of Reach (kinova_gen3, pd_joint_delta_pos, random actions) recorded by ManiSkill's
    RecordEpisode into ``out_dir/reach.h5`` (info_on_video=True breaks on numpy 2.4; no video)."""
    from mani_skill.utils.wrappers.record import RecordEpisode

    env = RecordEpisode(make("kinova_gen3", obs_mode="state", control_mode="pd_joint_delta_pos"),
                        output_dir=str(out_dir), save_video=False, save_trajectory=True, info_on_video=False,
                        trajectory_name="reach")
    rng = np.random.default_rng(0)
    try:
        for seed in seeds:
            env.reset(seed=seed)
            for a in random_actions(env, rng, steps):
                env.step(a)
    finally:
        env.close()
    return Path(out_dir) / "reach.h5"


def h5_leaves(group, prefix=""):
    import h5py

    out = {}
    for k in group:
        if isinstance(group[k], h5py.Group):
            out.update(h5_leaves(group[k], f"{prefix}{k}/"))
        else:
            out[prefix + k] = np.asarray(group[k])
    return out


def replay(traj, *extra):
    return subprocess.run(ROBOSEEK + ["replay", "--traj-path", str(traj), "--use-env-states", "--save-traj",
                                      "--allow-failure", *extra],
                          capture_output=True, text=True, timeout=300, env=ENV, stdin=subprocess.DEVNULL)


def test_replay_command_takes_maniskills_options():
    from dataclasses import fields

    from mani_skill.trajectory.replay_trajectory import Args

    from roboseek_ms.eval.replay import ReplayCmd

    assert [f.name for f in fields(ReplayCmd)] == [f.name for f in fields(Args)]


def test_replay_is_a_subcommand_with_help(capsys):
    from roboseek_ms.cli import main

    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0 and "replay" in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        main(["replay", "--help"])
    out = capsys.readouterr().out
    assert e.value.code == 0 and "--use-env-states" in out and "Replay by the recorded env states" in out
    with pytest.raises(SystemExit) as e:
        main(["replay", "--traj-path", "/nonexistent/reach.h5"])
    assert e.value.code != 0 and "no trajectory at" in capsys.readouterr().err


def test_roboseek_replay_by_env_states_reproduces_a_recorded_trajectory(tmp_path):
    import h5py

    traj = record(tmp_path, seeds=[3])
    r = replay(traj)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "Replayed 1 episodes, 1/1" in r.stdout, r.stdout[-2000:]
    out = tmp_path / "reach.state.pd_joint_delta_pos.physx_cpu.h5"
    assert out.is_file() and out.with_suffix(".json").is_file(), sorted(p.name for p in tmp_path.iterdir())
    with h5py.File(traj) as fa, h5py.File(out) as fb:
        a, b = h5_leaves(fa["traj_0"]), h5_leaves(fb["traj_0"])
    assert {"env_states/task/last_action", "env_states/task/prev_action", "env_states/actors/keypoint"} <= set(a)
    assert len(a["actions"]) == 15
    np.testing.assert_array_equal(a["actions"], b["actions"])
    # The replay steps from each recorded state and records where it lands; measured: at most
    # 6e-7 from the recording (float32 rounding), so 1e-5. Row 0 of env_states is left out:
    # ManiSkill 3.0.1's replay_cpu_sim overwrites the replay's first state with the recording's
    # second (it drops state 0 from its list before the overwrite); its obs row 0 is right.
    for key in [k for k in a if k.startswith("env_states/")]:
        assert a[key].shape == b[key].shape == (16, a[key].shape[-1]), key
        np.testing.assert_allclose(b[key][1:], a[key][1:], atol=1e-5, rtol=0, err_msg=key)
    np.testing.assert_allclose(b["obs"], a["obs"], atol=1e-5, rtol=0)
    np.testing.assert_array_equal(a["success"], b["success"])


def test_roboseek_replay_in_worker_processes(tmp_path):
    """-n 2 on the CPU backend: ManiSkill's process pool, whose spawned workers must register the
    envs themselves (without that: gymnasium's NameNotFound in each worker)."""
    traj = record(tmp_path, seeds=[3, 4], steps=5)
    r = replay(traj, "-n", "2")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "Replayed 2 episodes, 2/2" in r.stdout, r.stdout[-2000:]
    assert (tmp_path / "reach.state.pd_joint_delta_pos.physx_cpu.h5").is_file()


@pytest.mark.parametrize("world", ["library", "proxy-real"])
def test_drawer_placing_state_dict_restores_observation_step_machine_and_actions_in_flight(world):
    """The task base's own state (step index, controller targets, proxy-real's actions in flight)
    travels in the state dict. What a reset draws outside the state (proxy-real's physics and
    latency) is the seed's: restore after a reset with the same seed, as CEM's workers do."""
    env = gym.make("RoboSeek-DrawerPlacing-v1", world=world, obs_mode="state_dict", robot_init_qpos_noise=0.0)
    try:
        u = env.unwrapped
        rng = np.random.default_rng(2)
        env.reset(seed=5)
        for a in random_actions(env, rng, 6):
            obs, *_ = env.step(a)
        state = u.get_state_dict()
        assert {"step_index", "controller", "action_queue", "action_queue_len"} <= set(state["task"])
        saved = common.to_cpu_tensor(obs)
        after = random_actions(env, rng, 4)
        led_to = [common.to_cpu_tensor(env.step(a)[0]) for a in after]
        env.reset(seed=5)
        for a in random_actions(env, rng, 3):
            env.step(a)
        for restore in (state, unbatched_numpy(state)):
            u.set_state_dict(restore)
            assert_same(u.get_obs(), saved, "observation")
        u.set_state_dict(state)
        for a, o in zip(after, led_to):
            assert_same(env.step(a)[0], o, "observation after a step from the restored state")
    finally:
        env.close()


def test_roboseek_replay_reproduces_a_drawer_placing_trajectory(tmp_path):
    import h5py
    from mani_skill.utils.wrappers.record import RecordEpisode

    env = RecordEpisode(gym.make("RoboSeek-DrawerPlacing-v1", world="library", obs_mode="state"),
                        output_dir=str(tmp_path), save_video=False, save_trajectory=True, info_on_video=False,
                        trajectory_name="drawer")
    rng = np.random.default_rng(0)
    try:
        env.reset(seed=3)
        for a in random_actions(env, rng, 8):
            env.step(a)
    finally:
        env.close()
    r = replay(tmp_path / "drawer.h5")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "Replayed 1 episodes, 1/1" in r.stdout, r.stdout[-2000:]
    out = tmp_path / "drawer.state.pd_joint_delta_pos.physx_cpu.h5"
    with h5py.File(tmp_path / "drawer.h5") as fa, h5py.File(out) as fb:
        a, b = h5_leaves(fa["traj_0"]), h5_leaves(fb["traj_0"])
    assert "env_states/task/step_index" in a and "env_states/articulations/drawer_cabinet" in a
    for key in [k for k in a if k.startswith("env_states/")]:
        np.testing.assert_allclose(b[key][1:], a[key][1:], atol=1e-4, rtol=0, err_msg=key)
    np.testing.assert_allclose(b["obs"], a["obs"], atol=1e-4, rtol=0)

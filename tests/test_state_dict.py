"""ManiSkill's state-dict convention on RoboSeek-Reach-v1: ``set_state_dict(get_state_dict())``
restores everything the observation and reward read, including the task's own state (the last two
actions) that lives outside the simulator."""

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

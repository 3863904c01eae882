"""ManiSkill's checks on every registered RoboSeek task id, on each robot it declares
(``SUPPORTED_ROBOTS``), parametrised over the registry: obs modes, control modes, seeded reset,
the state round trip (get_state_dict / set_state_dict) and non-finite actions refused."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from mani_skill.utils import common

import roboseek_ms  # noqa: F401
from roboseek_ms.tasks.registry import task_class, task_ids

CASES = [(i, r) for i in task_ids() for r in task_class(i).SUPPORTED_ROBOTS]


def make(env_id, robot, **kw):
    kw.setdefault("obs_mode", "state_dict")
    return gym.make(env_id, robot_uids=robot, world="library", sim_backend="physx_cpu", **kw)


def flat(tree, prefix=""):
    if isinstance(tree, dict):
        out = {}
        for k, v in tree.items():
            out.update(flat(v, f"{prefix}{k}/"))
        return out
    return {prefix.rstrip("/"): torch.as_tensor(np.asarray(common.to_numpy(tree))).clone()}


def same(a, b, atol=1e-5):
    fa, fb = flat(a), flat(b)
    return fa.keys() == fb.keys() and all(torch.allclose(fa[k].float(), fb[k].float(), atol=atol) for k in fa)


def test_every_piper_and_gen3_task_is_in_the_registry():
    assert "RoboSeek-DrawerPickOut-v1" in task_ids() and "RoboSeek-DrawerPlacing-v1" in task_ids()
    assert ("RoboSeek-DrawerPickOut-v1", "piper") in CASES
    assert ("RoboSeek-MicrowavePlacing-v1", "piper") in CASES


@pytest.mark.parametrize("env_id,robot", CASES)
@pytest.mark.parametrize("obs_mode", ["state", "state_dict", "rgb"])
def test_obs_modes(env_id, robot, obs_mode):
    env = make(env_id, robot, obs_mode=obs_mode)
    try:
        obs, _ = env.reset(seed=0)
        if obs_mode == "state":
            assert obs.ndim == 2 and bool(torch.isfinite(obs).all())
        else:
            assert "agent" in obs and "extra" in obs
        if obs_mode == "rgb":
            rgb = next(iter(obs["sensor_data"].values()))["rgb"]
            assert rgb.dtype == torch.uint8 and rgb.float().std() > 5
        obs, r, *_ = env.step(env.action_space.sample() * 0)
        assert bool(torch.isfinite(torch.as_tensor(r)).all())
    finally:
        env.close()


@pytest.mark.parametrize("env_id,robot", CASES)
@pytest.mark.parametrize("control_mode", ["pd_joint_delta_pos", "pd_joint_pos"])
def test_control_modes(env_id, robot, control_mode):
    env = make(env_id, robot, control_mode=control_mode)
    try:
        env.reset(seed=0)
        env.step(env.action_space.sample())
    finally:
        env.close()


@pytest.mark.parametrize("env_id,robot", CASES)
def test_seeded_reset_state_round_trip_and_nan_actions_refused(env_id, robot):
    env = make(env_id, robot)
    try:
        u = env.unwrapped
        o0, _ = env.reset(seed=7)
        o1, _ = env.reset(seed=8)
        assert not same(o0, o1), "another seed, another placement"
        o2, _ = env.reset(seed=7)
        assert same(o0, o2), "the same seed, the same placement"
        rng = np.random.default_rng(0)
        for _ in range(3):
            env.step(rng.uniform(env.action_space.low, env.action_space.high).astype(np.float32))
        state = u.get_state_dict()
        saved = common.to_cpu_tensor(u.get_obs())
        a = rng.uniform(env.action_space.low, env.action_space.high).astype(np.float32)
        after = common.to_cpu_tensor(env.step(a)[0])
        for _ in range(3):
            env.step(rng.uniform(env.action_space.low, env.action_space.high).astype(np.float32))
        u.set_state_dict(state)
        assert same(u.get_obs(), saved), "set_state_dict restores the observation"
        assert same(env.step(a)[0], after, atol=1e-4), "and what a step from it leads to"
        bad = np.zeros(env.action_space.shape, dtype=np.float32)
        bad[..., 0] = np.nan
        with pytest.raises(ValueError, match="non-finite"):
            env.step(bad)
    finally:
        env.close()

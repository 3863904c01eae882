"""roboseek_ms.rl.vec_env: the multi-process physx_cpu vector env, ManiSkillVectorEnv's contract.

At most two simulator worker processes are alive at any time in this file (the shared env of
``TestSharedEnv`` is torn down before the other tests create theirs)."""

import os
import signal
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np
import pytest
import torch

import roboseek_ms  # noqa: F401
from roboseek_ms.rl.vec_env import CpuVectorEnv, make_batched_env

ENV_ID = "RoboSeek-Reach-v1"
KW = {"robot_uids": "piper", "obs_mode": "state_dict"}
ACT_DIM = 7  # piper: 6 arm joints + 1 gripper


def leaves(tree, prefix=""):
    """{"a/b": tensor} of a nested dict of tensors."""
    out = {}
    for k, v in tree.items():
        if isinstance(v, dict):
            out.update(leaves(v, f"{prefix}{k}/"))
        else:
            out[prefix + k] = v
    return out


def pinned_options(tcp, offset_x):
    """Reset options putting each env's keypoint at its TCP pose shifted by offset_x[i] along x."""
    pos = tcp[:, :3].clone()
    pos[:, 0] += torch.as_tensor(offset_x, dtype=pos.dtype)
    return {"keypoint_pos": pos, "keypoint_quat": tcp[:, 3:].clone()}


def proc_gone(pid):
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] in ("Z", "X")
    except FileNotFoundError:
        return True


@pytest.fixture(scope="class")
def venv():
    with CpuVectorEnv(ENV_ID, num_envs=2, num_workers=2, env_kwargs=KW, seed=0) as v:
        yield v


class TestSharedEnv:
    def test_shapes_and_dtypes(self, venv):
        n = 2
        assert venv.num_envs == n and venv.device == torch.device("cpu")
        assert venv.max_episode_steps == 100
        assert venv.single_action_space.shape == (ACT_DIM,)
        assert venv.action_space.shape == (n, ACT_DIM)
        obs, info = venv.reset(seed=0)
        flat = leaves(obs)
        assert set(flat) == {
            "agent/qpos",
            "agent/qvel",
            "extra/joint_sin",
            "extra/joint_cos",
            "extra/prev_action",
            "extra/keypoint_pose",
            "extra/tcp_pose",
        }
        space = venv.single_observation_space
        for key, x in flat.items():
            group, name = key.split("/")
            assert isinstance(x, torch.Tensor) and x.dtype == torch.float32, key
            assert x.shape == (n, *space[group][name].shape), key
        assert flat["extra/keypoint_pose"].shape == (n, 7)
        assert info["elapsed_steps"].shape == (n,) and (info["elapsed_steps"] == 0).all()
        assert info["success"].dtype == torch.bool and info["success"].shape == (n,)

        actions = torch.from_numpy(venv.action_space.sample())
        obs, reward, terminated, truncated, info = venv.step(actions)
        assert reward.dtype == torch.float32 and reward.shape == (n,)
        assert terminated.dtype == torch.bool and terminated.shape == (n,)
        assert truncated.dtype == torch.bool and truncated.shape == (n,)
        assert torch.isfinite(reward).all()
        assert torch.allclose(obs["extra"]["prev_action"], actions.clamp(-1, 1), atol=1e-6)
        assert (info["elapsed_steps"] == 1).all()
        for term in ("dist", "ori_err", "action_l2"):
            assert info[f"reward/{term}"].shape == (n,), term
        # the l2 term is per env: the two rows differ with different actions
        assert torch.allclose(
            info["reward/action_l2"], (actions.clamp(-1, 1) ** 2).sum(-1), rtol=1e-5
        )
        with pytest.raises(ValueError, match="shape"):
            venv.step(torch.zeros(3, ACT_DIM))

    def test_same_step_partial_reset_with_final_observation(self, venv):
        obs, _ = venv.reset(seed=1)
        tcp = obs["extra"]["tcp_pose"]
        options = pinned_options(tcp, [0.0, 0.2])
        obs, info = venv.reset(seed=1, options=options)
        keypoints = obs["extra"]["keypoint_pose"]
        assert torch.allclose(keypoints[:, :3], options["keypoint_pos"], atol=1e-6)
        assert bool(info["success"][0]) and not bool(info["success"][1])

        obs, _, terminated, truncated, info = venv.step(torch.zeros(2, ACT_DIM))
        assert terminated.tolist() == [True, False]
        assert truncated.tolist() == [False, False]
        for key in ("final_observation", "final_info", "_final_info", "_final_observation"):
            assert key in info, key
        assert info["_final_info"].tolist() == [True, False]
        assert info["_final_observation"].tolist() == [True, False]
        final = info["final_observation"]
        # the true last observation of env 0 holds the keypoint we pinned
        assert torch.allclose(
            final["extra"]["keypoint_pose"][0, :3], options["keypoint_pos"][0], atol=1e-6
        )
        assert torch.allclose(final["extra"]["keypoint_pose"][0], keypoints[0], atol=1e-6)
        assert info["final_info"]["success"].tolist() == [True, False]
        assert info["final_info"]["elapsed_steps"].tolist() == [1, 1]
        # env 0 was reset in this step: new keypoint, elapsed steps back to 0; env 1 goes on
        assert not torch.allclose(obs["extra"]["keypoint_pose"][0], keypoints[0], atol=1e-3)
        assert info["elapsed_steps"].tolist() == [0, 1]
        for key, x in leaves(obs).items():
            assert torch.equal(x[1], leaves(final)[key][1]), key
        assert torch.allclose(obs["extra"]["keypoint_pose"][1], keypoints[1], atol=1e-6)

        # a step where nobody is done carries no final_* keys
        obs, _, terminated, truncated, info = venv.step(torch.zeros(2, ACT_DIM))
        assert not (terminated | truncated).any()
        assert not any(k.startswith(("final", "_final")) for k in info)

    def test_reset_env_idx_only_resets_those_envs(self, venv):
        obs0, _ = venv.reset(seed=2)
        venv.step(torch.full((2, ACT_DIM), 0.05))
        obs1, *_ = venv.step(torch.full((2, ACT_DIM), 0.05))
        pos = torch.tensor([[0.25, 0.01, 0.12]])
        quat = obs0["extra"]["keypoint_pose"][1:, 3:]
        obs2, info = venv.reset(
            options={"env_idx": torch.tensor([1]), "keypoint_pos": pos, "keypoint_quat": quat}
        )
        for key, x in leaves(obs2).items():
            assert x.shape[0] == 2, key
            assert torch.equal(x[0], leaves(obs1)[key][0]), key  # env 0 untouched
        assert torch.allclose(obs2["extra"]["keypoint_pose"][1, :3], pos[0], atol=1e-6)
        assert torch.equal(obs2["extra"]["prev_action"][1], torch.zeros(ACT_DIM))
        assert info["elapsed_steps"].tolist() == [2, 0]

    def test_call_and_worker_errors(self, venv):
        assert venv.call("robot_uids") == ["piper", "piper"]
        infos = venv.call("get_info")
        assert len(infos) == 2 and infos[0]["success"].shape == (1,)
        with pytest.raises(RuntimeError, match="no_such_method") as err:
            venv.call("no_such_method")
        assert "Traceback" in str(err.value) and "AttributeError" in str(err.value)
        # the env is still usable after a worker error
        obs, _ = venv.reset(seed=0)
        assert obs["extra"]["tcp_pose"].shape == (2, 7)


def test_truncation_resets_every_env_with_ignore_terminations():
    kw = dict(KW, max_episode_steps=3)
    with CpuVectorEnv(
        ENV_ID, num_envs=2, num_workers=1, env_kwargs=kw, seed=3, ignore_terminations=True
    ) as venv:
        assert venv.max_episode_steps == 3
        obs, _ = venv.reset()
        obs, _ = venv.reset(seed=3, options=pinned_options(obs["extra"]["tcp_pose"], [0.0, 0.2]))
        pinned = obs["extra"]["keypoint_pose"].clone()
        # step 1: env 0 succeeds, but terminations are ignored: nothing is reset
        obs, _, terminated, truncated, info = venv.step(torch.zeros(2, ACT_DIM))
        assert info["success"].tolist() == [True, False]
        assert terminated.tolist() == [False, False] and truncated.tolist() == [False, False]
        assert "final_observation" not in info
        assert torch.allclose(obs["extra"]["keypoint_pose"], pinned, atol=1e-6)
        action = torch.full((2, ACT_DIM), 0.1)
        obs, _, terminated, truncated, info = venv.step(action)
        assert not truncated.any() and info["elapsed_steps"].tolist() == [2, 2]
        obs, _, terminated, truncated, info = venv.step(action)
        assert truncated.tolist() == [True, True] and terminated.tolist() == [False, False]
        assert info["_final_info"].tolist() == [True, True]
        assert info["final_info"]["elapsed_steps"].tolist() == [3, 3]
        assert info["elapsed_steps"].tolist() == [0, 0]
        final = info["final_observation"]
        assert torch.allclose(final["extra"]["prev_action"], action)
        assert torch.allclose(final["extra"]["keypoint_pose"], pinned, atol=1e-6)
        # the new observations come from a reset: no previous action, fresh keypoints
        assert torch.equal(obs["extra"]["prev_action"], torch.zeros(2, ACT_DIM))
        assert not torch.allclose(obs["extra"]["keypoint_pose"], pinned, atol=1e-3)


def _rollout(num_workers, seed):
    kw = dict(KW, max_episode_steps=2)
    rng = np.random.default_rng(0)
    with CpuVectorEnv(
        ENV_ID, num_envs=2, num_workers=num_workers, env_kwargs=kw, seed=seed
    ) as venv:
        obs, _ = venv.reset()  # the constructor's seed: env i gets seed + i
        out = [leaves(obs)]
        for _ in range(3):  # the auto-reset at step 2 is unseeded
            a = torch.from_numpy(rng.uniform(-1, 1, (2, ACT_DIM)).astype(np.float32))
            obs, reward, *_ = venv.step(a)
            out.append(dict(leaves(obs), reward=reward))
        other, _ = venv.reset(seed=seed + 1)
        out.append(leaves(other))
    return out


def test_determinism_under_a_seed():
    a = _rollout(num_workers=2, seed=7)
    b = _rollout(num_workers=1, seed=7)  # another split over workers, same numbers
    for step, (x, y) in enumerate(zip(a, b)):
        assert x.keys() == y.keys()
        for key in x:
            assert torch.equal(x[key], y[key]), (step, key)
    kp = "extra/keypoint_pose"
    # the auto-reset (after step 2) drew new keypoints, different in the two envs
    assert not torch.allclose(a[2][kp], a[1][kp])
    assert not torch.allclose(a[2][kp][0], a[2][kp][1], atol=1e-3)
    # reset(seed=8): env 0 gets seed 8, as env 1 did under seed 7 (seed + i); env 1 gets 9
    assert not torch.allclose(a[4][kp], a[0][kp], atol=1e-3)
    for key in a[0]:
        assert torch.equal(a[4][key][0], a[0][key][1]), key


def test_contract_matches_maniskill_vector_env():
    from mani_skill.vector.wrappers.gymnasium import ManiSkillVectorEnv

    kw = dict(KW, robot_init_qpos_noise=0.0)  # so that the unseeded auto-resets agree too
    ref = ManiSkillVectorEnv(
        gym.make(ENV_ID, num_envs=1, sim_backend="physx_cpu", **kw), auto_reset=True
    )
    try:
        with CpuVectorEnv(ENV_ID, num_envs=1, env_kwargs=kw, seed=5) as venv:
            (o_ref, i_ref), (o, i) = ref.reset(seed=5), venv.reset(seed=5)
            for key, x in leaves(o_ref).items():
                assert torch.allclose(leaves(o)[key], x, atol=1e-6), key
            options = pinned_options(o["extra"]["tcp_pose"], [0.0])
            (o_ref, i_ref), (o, i) = (
                ref.reset(seed=5, options=options),
                venv.reset(seed=5, options=options),
            )
            assert set(i) == set(i_ref)
            for key, x in leaves(o_ref).items():
                assert torch.allclose(leaves(o)[key], x, atol=1e-6), key

            zero = torch.zeros(1, ACT_DIM)
            r_ref, r = ref.step(zero), venv.step(zero)
            o_ref, rew_ref, te_ref, tr_ref, i_ref = r_ref
            o, rew, te, tr, i = r
            assert te.tolist() == te_ref.tolist() == [True]
            assert tr.tolist() == tr_ref.tolist() == [False]
            assert (
                rew.dtype == rew_ref.dtype and te.dtype == te_ref.dtype and tr.dtype == tr_ref.dtype
            )
            assert torch.allclose(rew, rew_ref, atol=1e-5)
            assert set(i) == set(i_ref)
            assert set(i["final_info"]) == set(i_ref["final_info"])
            assert i["_final_info"].tolist() == i_ref["_final_info"].tolist() == [True]
            for key, x in leaves(i_ref["final_observation"]).items():
                assert torch.allclose(leaves(i["final_observation"])[key], x, atol=1e-5), key
            for key, x in i_ref["final_info"].items():
                if isinstance(x, torch.Tensor):
                    assert i["final_info"][key].dtype == x.dtype, key
                    assert torch.allclose(i["final_info"][key].float(), x.float(), atol=1e-5), key
            assert i["elapsed_steps"].tolist() == i_ref["elapsed_steps"].tolist() == [0]
            # after the auto-reset: everything but the (randomly drawn) keypoint agrees
            for _ in range(2):
                for key, x in leaves(o_ref).items():
                    if key != "extra/keypoint_pose":
                        assert torch.allclose(leaves(o)[key], x, atol=1e-5), key
                o_ref, *_ = ref.step(zero)
                o, *_ = venv.step(zero)
    finally:
        ref.close()


def test_make_batched_env_on_cpu_and_close():
    with pytest.raises(ValueError, match="'auto', 'cpu', 'gpu'"):
        make_batched_env(ENV_ID, 2, sim_backend="tpu", **KW)
    cuda = torch.cuda.is_available()
    if not cuda:
        with pytest.raises(RuntimeError, match="CUDA"):
            make_batched_env(ENV_ID, 2, sim_backend="gpu", **KW)
    venv = make_batched_env(ENV_ID, 1, sim_backend="cpu" if cuda else "auto", seed=0, **KW)
    with venv:
        assert isinstance(venv, CpuVectorEnv) and venv.num_envs == 1
        pids = venv.worker_pids
        obs, _ = venv.reset()
        assert obs["extra"]["tcp_pose"].shape == (1, 7)
    assert venv.closed and all(proc_gone(p) for p in pids)
    venv.close()  # idempotent
    with pytest.raises(RuntimeError, match="closed"):
        venv.step(torch.zeros(1, ACT_DIM))


def test_a_dead_worker_raises_instead_of_hanging():
    with CpuVectorEnv(ENV_ID, num_envs=1, env_kwargs=KW) as venv:
        venv.reset()
        (pid,) = venv.worker_pids
        os.kill(pid, signal.SIGKILL)
        with pytest.raises(RuntimeError, match=f"pid {pid}"):
            venv.step(torch.zeros(1, ACT_DIM))
    assert venv.closed and proc_gone(pid)


def test_argument_errors():
    with pytest.raises(ValueError, match="num_envs.*0"):
        CpuVectorEnv(ENV_ID, num_envs=0)
    with pytest.raises(ValueError, match="num_workers.*0"):
        CpuVectorEnv(ENV_ID, num_envs=2, num_workers=0)
    with pytest.raises(ValueError, match="num_workers.*3"):
        CpuVectorEnv(ENV_ID, num_envs=2, num_workers=3)


def test_env_creation_error_surfaces():
    with pytest.raises(RuntimeError, match="unknown robot_uids") as err:
        CpuVectorEnv(ENV_ID, num_envs=1, env_kwargs={"robot_uids": "no_such_robot"})
    assert "Traceback" in str(err.value)


def test_workers_exit_when_the_parent_dies():
    code = (
        "import os, signal, sys\n"
        "from roboseek_ms.rl.vec_env import CpuVectorEnv\n"
        f"v = CpuVectorEnv({ENV_ID!r}, num_envs=1, env_kwargs=dict(robot_uids='piper'))\n"
        "print(*v.worker_pids, flush=True)\n"
        "os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    res = subprocess.run(
        [sys.executable, "-c", code],
        check=False,
        capture_output=True,
        text=True,
        timeout=120,
        env=dict(os.environ),
    )
    assert res.returncode == -9, res.stderr[-2000:]
    pids = [int(p) for p in res.stdout.split()]
    assert len(pids) == 1
    deadline = time.time() + 15
    while time.time() < deadline and not all(proc_gone(p) for p in pids):
        time.sleep(0.2)
    assert all(proc_gone(p) for p in pids), pids

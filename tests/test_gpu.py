"""The GPU simulator path (physx_cuda): ManiSkill's GPU vector env under our batched contract,
domain randomisation per sub-scene, and ``roboseek train`` / ``eval-actuator`` on it.

Every test here needs CUDA and is skipped without it (this project's CPU machines have none);
``bench/gpu_check.sh`` runs them on a machine that has one."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

import roboseek_ms  # noqa: F401

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA for physx_cuda (none on this machine)"),
]

ENV_ID = "RoboSeek-Reach-v1"
KW = {"robot_uids": "piper", "obs_mode": "state_dict"}
ROBOSEEK = [sys.executable, "-m", "roboseek_ms.cli"]


def run(args, timeout=600):
    return subprocess.run(ROBOSEEK + args, capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL)


def test_gpu_vector_env_partial_reset_and_final_observation():
    from roboseek_ms.rl.vec_env import make_batched_env

    venv = make_batched_env(ENV_ID, 2, sim_backend="gpu", seed=1, **KW)
    try:
        assert venv.device.type == "cuda" and venv.max_episode_steps == 100
        obs, _ = venv.reset(seed=1)
        tcp = obs["extra"]["tcp_pose"]
        pos = tcp[:, :3].clone()
        pos[1, 0] += 0.2
        options = {"keypoint_pos": pos, "keypoint_quat": tcp[:, 3:].clone()}
        obs, info = venv.reset(seed=1, options=options)
        keypoints = obs["extra"]["keypoint_pose"].clone()
        assert bool(info["success"][0]) and not bool(info["success"][1])
        obs, _, terminated, truncated, info = venv.step(torch.zeros(2, 7, device=venv.device))
        assert terminated.tolist() == [True, False] and truncated.tolist() == [False, False]
        assert info["_final_info"].tolist() == [True, False]
        final = info["final_observation"]
        assert torch.allclose(final["extra"]["keypoint_pose"][0], keypoints[0], atol=1e-5)
        assert not torch.allclose(obs["extra"]["keypoint_pose"][0], keypoints[0], atol=1e-3)
        assert torch.allclose(obs["extra"]["keypoint_pose"][1], keypoints[1], atol=1e-5)
        assert info["final_info"]["success"].tolist() == [True, False]
    finally:
        venv.close()


def test_gpu_domain_randomization_differs_per_sub_scene():
    import gymnasium as gym

    from roboseek_ms.tasks.reach import ReachRandomization

    r = ReachRandomization()
    env = gym.make(ENV_ID, num_envs=4, sim_backend="physx_cuda", domain_randomization=True, **KW)
    try:
        env.reset(seed=0)
        agent = env.unwrapped.agent
        joint = agent.robot.active_joints_map[agent.arm_joint_names[0]]
        k = np.array([o.stiffness for o in joint._objs])
        k0 = float(agent.arm_stiffness[0])
        assert len(set(np.round(k, 3))) == 4, f"one draw per sub-scene, got {k}"
        assert np.all(k >= k0 * r.stiffness_scale[0] - 1e-3) and np.all(k <= k0 * r.stiffness_scale[1] + 1e-3)
        link = max(agent.robot.links, key=lambda lk: lk._objs[0].mass)
        masses = np.array([o.mass for o in link._objs])
        assert len(set(np.round(masses, 6))) == 4, f"link masses per sub-scene, got {masses}"
        for _ in range(5):  # it steps with the drawn dynamics
            env.step(torch.zeros(4, 7, device=env.unwrapped.device))
    finally:
        env.close()


def test_train_ppo_and_dagger_on_the_gpu_then_eval(tmp_path):
    common = ["train", "--robot", "piper", "--backend", "gpu", "--num-envs", "64", "--num-steps", "8",
              "--arch", "mlp", "--no-progress"]
    r = run(common + ["--num-minibatches", "2", "--total-steps", "1024", "--out", str(tmp_path / "ppo")])
    assert r.returncode == 0, r.stderr[-3000:]
    rep = json.loads((tmp_path / "ppo" / "train_report.json").read_text())
    assert rep["device"].startswith("cuda") and rep["global_step"] == 1024
    r = run(common + ["--total-steps", "1024", "--finetune-method", "dagger", "--pretrain-batch", "256",
                      "--pretrain-updates", "2", "--out", str(tmp_path / "dagger")])
    assert r.returncode == 0, r.stderr[-3000:]
    report = tmp_path / "eval.json"
    r = run(["eval-actuator", "--robot", "piper", "--checkpoint", str(tmp_path / "dagger" / "checkpoint.pt"),
             "--backend", "gpu", "--episodes", "8", "--num-envs", "8", "--max-episode-steps", "10",
             "--report", str(report), "--no-progress"])
    assert r.returncode == 0, r.stderr[-3000:]
    assert json.loads(report.read_text())["episodes"] == 8


def test_packaged_actuator_reaches_in_gpu_physics(tmp_path):
    """The packaged Piper actuator (trained in CPU physics) judged in GPU physics."""
    report = tmp_path / "eval.json"
    r = run(["eval-actuator", "--robot", "piper", "--backend", "gpu", "--episodes", "64", "--num-envs", "64",
             "--report", str(report), "--no-progress"])
    assert r.returncode == 0, r.stderr[-3000:]
    rep = json.loads(report.read_text())
    assert rep["episodes"] == 64 and rep["success_rate"] >= 0.9, rep["success_rate"]

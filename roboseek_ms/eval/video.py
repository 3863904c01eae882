"""Offscreen episode videos through ManiSkill's RecordEpisode, on the CPU renderer."""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from roboseek_ms.execute.scripted import IKReachPolicy
from roboseek_ms.policy.actor_critic import actuator_inputs
from roboseek_ms.policy.checkpoint import load_actuator, packaged_checkpoint
from roboseek_ms.tasks.registry import env_ids as roboseek_env_ids  # noqa: F401  (the old name)
from roboseek_ms.tasks.registry import make_env
from roboseek_ms.utils.io import temp_dir
from roboseek_ms.utils.render_device import require_render_device

POLICIES = ("actuator", "ik", "random", "zero")


@dataclass
class EpisodeSummary:
    out: str
    frames: int
    steps: int
    success: bool
    position_error_m: float | None
    orientation_error_rad: float | None


def write_video(frames: list[np.ndarray], out: Path, fps: int = 20) -> Path:
    """mp4 from RGB frames, written beside ``out`` and moved into place (the one mp4 writer)."""
    from mani_skill.utils.visualization.misc import images_to_video

    tmp = temp_dir(out)
    try:
        images_to_video(frames, str(tmp), "video", fps=fps, verbose=False)
        os.replace(tmp / "video.mp4", out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def record_episode(
    env_id: str,
    robot: str,
    out: str | os.PathLike,
    policy: str = "ik",
    seed: int = 0,
    max_steps: int = 60,
    episodes: int = 1,
    env_kwargs: dict | None = None,
    checkpoint: str | os.PathLike | None = None,
) -> EpisodeSummary:
    """Render ``episodes`` episodes into one mp4 at ``out`` (written to a temporary folder, then
    moved into place)."""
    from mani_skill.utils.wrappers.record import RecordEpisode

    if policy not in POLICIES:
        raise ValueError(f"unknown policy {policy!r}; valid: {list(POLICIES)}")
    out = Path(out)
    if out.suffix != ".mp4":
        raise ValueError(f"--out must name an .mp4 file, got {str(out)!r}")
    require_render_device()
    out.parent.mkdir(parents=True, exist_ok=True)
    env = make_env(env_id, robot, obs_mode="state_dict", render_mode="rgb_array", **(env_kwargs or {}))
    tmp = temp_dir(out)
    frames = steps = 0
    info: dict = {}
    try:
        # info_on_video=False: the overlay breaks on numpy 2.4
        env = RecordEpisode(env, output_dir=str(tmp), save_trajectory=False, save_video=True,
                            info_on_video=False, video_fps=20, max_steps_per_video=None,
                            save_on_reset=False, record_reward=False)
        u = env.unwrapped
        for ep in range(episodes):
            obs, _ = env.reset(seed=seed + ep)
            ik = actuator = None
            if policy == "actuator":

                actuator, _ = load_actuator(checkpoint or packaged_checkpoint(robot), robot=robot)
            if policy == "ik":

                ik = IKReachPolicy(robot, u.agent.arm_delta_limit)
            for _ in range(max_steps):
                if actuator is not None:

                    a = actuator.act(actuator_inputs(obs, actuator.cfg.num_joints), deterministic=True)[0]
                    action = torch.cat([a.clamp(-1, 1), torch.ones(a.shape[0], 1)], -1)
                elif ik is not None:
                    kp = obs["extra"]["keypoint_pose"]
                    action = ik(u.agent.arm_qpos, kp[:, :3], kp[:, 3:])
                elif policy == "random":
                    action = env.action_space.sample()
                else:
                    action = np.zeros(env.action_space.shape, dtype=np.float32)
                obs, _, terminated, truncated, info = env.step(action)
                steps += 1
                if bool(torch.as_tensor(truncated).any()):
                    break
        frames = len(env.render_images)
        env.flush_video(name="episode", save=True)
        produced = tmp / "episode.mp4"
        if not produced.exists():
            raise RuntimeError(f"RecordEpisode wrote no video in {tmp}")
        os.replace(produced, out)
    finally:
        env.close()
        shutil.rmtree(tmp, ignore_errors=True)

    def scalar(key):
        v = info.get(key)
        return None if v is None else float(torch.as_tensor(v).reshape(-1)[0])

    succ = info.get("success")
    return EpisodeSummary(str(out), frames, steps, bool(torch.as_tensor(succ).any()) if succ is not None else False,
                          scalar("position_error"), scalar("orientation_error"))

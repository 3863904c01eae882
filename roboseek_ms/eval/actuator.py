"""``roboseek eval-actuator``: judge an actuator on held-out keypoints in ManiSkill physics."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from roboseek_ms.agents import ROBOT_UIDS
from roboseek_ms.agents.model import robot_model
from roboseek_ms.policy.actor_critic import actuator_inputs
from roboseek_ms.policy.checkpoint import load_actuator, packaged_checkpoint
from roboseek_ms.rl.device import DeviceEnv
from roboseek_ms.rl.imitation import ObsIKExpert
from roboseek_ms.tasks.reach_twin import KinematicReachEnv
from roboseek_ms.rl.vec_env import make_batched_env
from roboseek_ms.utils.flags import PositiveInt
from roboseek_ms.utils.io import check_output_path


@dataclass(frozen=True)
class EvalActuatorConfig:
    """Judge an actuator on held-out keypoints in ManiSkill physics; write a JSON report."""

    robot: str = "kinova_gen3"
    checkpoint: Path | None = None
    """Checkpoint to judge (default: the packaged actuator of --robot)."""
    episodes: PositiveInt = 500
    seed: int = 10_000
    """Seeds at or above 10000 are held out: training runs use small seeds."""
    num_envs: PositiveInt = 4
    num_workers: int = 0
    backend: str = "auto"
    """auto / cpu / gpu: ManiSkill physics; twin: the kinematic twin (quick checks only)."""
    max_episode_steps: PositiveInt = 100
    stop_at_success: bool = False
    """End an episode the first time the TCP is within tolerance (errors are then measured there,
    just inside 1 cm). Off (the default): every episode runs its full length, reach and hold, and
    success and errors are judged at its last step, as the executor needs the TCP to stay put."""
    expert: bool = False
    """Judge the IK expert (damped least squares to the keypoint, then joint steps; the DAgger
    teacher) instead of a checkpoint: the ceiling a learned actuator is compared with."""
    report: Path | None = None
    progress: bool = True

    def __post_init__(self):

        if self.robot not in ROBOT_UIDS:
            raise ValueError(f"--robot: unknown robot uid {self.robot!r}; valid: {list(ROBOT_UIDS)}")
        if self.episodes < 1 or self.num_envs < 1:
            raise ValueError(f"--episodes and --num-envs must be >= 1, got {self.episodes}, {self.num_envs}")
        if self.backend not in ("auto", "cpu", "gpu", "twin"):
            raise ValueError(f"--backend: unknown {self.backend!r}; valid: ['auto', 'cpu', 'gpu', 'twin']")
        check_output_path(self.report)


def evaluate_actuator(cfg: EvalActuatorConfig) -> dict:
    from tqdm.auto import tqdm


    n = robot_model(cfg.robot).chain.dof
    if cfg.expert:
        ckpt, policy, meta = None, None, {}
    else:
        ckpt = Path(cfg.checkpoint) if cfg.checkpoint is not None else packaged_checkpoint(cfg.robot)
        policy, meta = load_actuator(ckpt, robot=cfg.robot)
        if policy.cfg.num_joints != n:
            raise ValueError(f"checkpoint {ckpt}: {policy.cfg.num_joints} arm joints, robot {cfg.robot} has {n}")
    num_envs = min(cfg.num_envs, cfg.episodes)
    if cfg.backend == "twin":

        env = KinematicReachEnv(cfg.robot, num_envs, randomization=None, seed=cfg.seed,
                                max_episode_steps=cfg.max_episode_steps, terminate_on_success=cfg.stop_at_success)
    else:

        extra = {"num_workers": cfg.num_workers} if cfg.num_workers else {}
        env = make_batched_env("RoboSeek-Reach-v1", num_envs, sim_backend=cfg.backend, seed=cfg.seed,
                               robot_uids=cfg.robot, obs_mode="state_dict", control_mode="pd_joint_delta_pos",
                               max_episode_steps=cfg.max_episode_steps, terminate_on_success=cfg.stop_at_success,
                               **extra)

    env = DeviceEnv(env, "cpu")  # the GPU vector env's tensors are judged here on the CPU
    expert = ObsIKExpert(cfg.robot, num_envs) if cfg.expert else None
    # a fixed quota of episodes per env, so that quick (successful) episodes are not over-counted
    quota = np.full(num_envs, cfg.episodes // num_envs)
    quota[: cfg.episodes % num_envs] += 1
    done_count = np.zeros(num_envs, dtype=int)
    reached = torch.zeros(num_envs, dtype=torch.bool)  # within tolerance at some step of the episode
    results: list[dict] = []
    t0 = time.time()
    steps = 0
    try:
        obs, _ = env.reset(seed=cfg.seed)
        if expert is not None:
            expert.replan(obs, torch.arange(num_envs))
        bar = tqdm(total=cfg.episodes, disable=not cfg.progress, desc="eval", unit="ep")
        while (done_count < quota).any():
            with torch.no_grad():
                if expert is not None:
                    a = expert.action(obs)
                else:
                    a, _, _ = policy.act(actuator_inputs(obs, n), deterministic=True)
            action = torch.cat([a.clamp(-1, 1), torch.ones(a.shape[0], 1)], -1)
            obs, _, terminated, truncated, info = env.step(action)
            steps += num_envs
            if "final_info" not in info:
                reached |= torch.as_tensor(info["success"]).bool().cpu()
                continue
            fi, mask = info["final_info"], info["_final_info"].bool().cpu()
            if expert is not None:
                expert.replan(obs, torch.nonzero(mask)[:, 0])
            reached_now = reached | torch.as_tensor(fi["success"]).bool().cpu()
            reached = reached_now & ~mask  # the envs that ended start a new episode
            for i in torch.nonzero(mask)[:, 0].tolist():
                if done_count[i] >= quota[i]:
                    continue
                done_count[i] += 1
                results.append({
                    "env": i,
                    "success": bool(fi["success"][i]),
                    "reached": bool(reached_now[i]),
                    "position_error_m": float(fi["position_error"][i]),
                    "orientation_error_rad": float(fi["orientation_error"][i]),
                    "steps": int(fi["elapsed_steps"][i]) if "elapsed_steps" in fi else None,
                })
                bar.update(1)
        bar.close()
    finally:
        env.close()
    pos = np.array([r["position_error_m"] for r in results])
    rot = np.array([r["orientation_error_rad"] for r in results])
    succ = np.array([r["success"] for r in results])
    steps_ok = [r["steps"] for r in results if r["success"] and r["steps"] is not None]
    report = {
        "command": "eval-actuator",
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()},
        "checkpoint": str(ckpt) if ckpt is not None else "IK expert",
        "checkpoint_git_revision": meta.get("git_revision"),
        "checkpoint_global_step": meta.get("global_step"),
        "world": "twin" if cfg.backend == "twin" else "maniskill",
        "episodes": len(results),
        "seed": cfg.seed,
        "success_rate": float(succ.mean()),
        "reached_rate": float(np.mean([r["reached"] for r in results])),
        "judged_at": "first success" if cfg.stop_at_success else f"the last of {cfg.max_episode_steps} steps (reach and hold)",
        "position_error_median_m": float(np.median(pos)),
        "position_error_p90_m": float(np.percentile(pos, 90)),
        "orientation_error_median_rad": float(np.median(rot)),
        "steps_to_success_median": float(np.median(steps_ok)) if steps_ok else None,
        "success_pos_tol_m": 0.01,
        "success_rot_tol_rad": 0.1,
        "wall_time_s": time.time() - t0,
        "env_steps": steps,
        "trials": results,
    }
    return report


def summary(r: dict) -> str:
    return (f"{r['episodes']} episodes ({r['world']}, seed {r['seed']}): success {100 * r['success_rate']:.1f}% "
            f"at 1 cm / 0.1 rad judged at {r['judged_at']} (reached at some step: {100 * r['reached_rate']:.1f}%); "
            f"median position error {1000 * r['position_error_median_m']:.1f} mm, "
            f"median orientation error {r['orientation_error_median_rad']:.3f} rad ({r['wall_time_s']:.0f} s)")

"""The on-policy loop: rollouts from a batched env, PPO updates, logging and checkpoints.

The runner knows the batched-env contract only (``reset``/``step`` returning batched tensors with
``final_observation``/``final_info`` on same-step resets); it does not know whether it drives the
kinematic twin, a multi-process CPU vector env or ManiSkill's GPU vector env.
"""

from __future__ import annotations

import os
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from roboseek_ms.policy.actor_critic import ActorCritic, ActuatorConfig, actuator_inputs
from roboseek_ms.policy.checkpoint import check_checkpoint, checkpoint_weights, load_weights, read_checkpoint
from roboseek_ms.rl.curriculum import RewardCurriculum
from roboseek_ms.rl.device import DeviceEnv, resolve_device, tree_to
from roboseek_ms.rl.ppo import PPO, PPOConfig
from roboseek_ms.tasks.rewards import reach_reward
from roboseek_ms.utils.io import save_atomic

REWARD_TERMS = ("dist", "dist_coarse", "dist_fine", "ori_err", "action_l2", "action_rate", "joint_vel")


def git_revision(path: str | os.PathLike | None = None) -> str:
    root = Path(path or Path(__file__).resolve().parents[2])
    try:
        out = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10)
        rev = out.stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return (rev + ("-dirty" if dirty else "")) if rev else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def numpy_rng_state() -> dict:
    """NumPy's global RNG state as tensors and plain values (a checkpoint loads weights-only)."""
    name, keys, pos, has_gauss, cached = np.random.get_state()
    return {"name": name, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
            "has_gauss": int(has_gauss), "cached_gaussian": float(cached)}


def set_numpy_rng_state(state) -> None:
    """From :func:`numpy_rng_state`, or the tuple older checkpoints hold."""
    if isinstance(state, dict):
        state = (state["name"], state["keys"].numpy().astype(np.uint32), state["pos"], state["has_gauss"],
                 state["cached_gaussian"])
    np.random.set_state(state)


def step_terms(info: dict) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """Reward terms and success of the step just taken. Envs that were reset in this step report
    their episode's last step in ``final_info``."""
    terms = {k: info[f"reward/{k}"].clone().float() for k in REWARD_TERMS}
    success = info["success"].clone().bool()
    if "final_info" in info:
        mask = info["_final_info"].bool()
        fi = info["final_info"]
        for k in REWARD_TERMS:
            terms[k][mask] = fi[f"reward/{k}"][mask].float()
        success[mask] = fi["success"][mask].bool()
    return terms, success


@dataclass
class RunnerConfig:
    total_steps: int
    log_dir: str
    seed: int = 0
    save_every: int = 10
    """Iterations between checkpoints (the last one is always saved)."""
    gripper_action: float = 1.0
    """What the actuator sends to the gripper while reaching (+1: open)."""
    progress: bool = True
    value_warmup_iters: int = 0
    """First iterations that fit the critic only (after loading pre-trained actor weights)."""
    extra_config: dict = field(default_factory=dict)


class OnPolicyRunner:
    """``device``: where the policy, PPO and the rollouts live ("auto": the env's device, so CUDA
    with ManiSkill's GPU vector env); the env is wrapped in :class:`DeviceEnv` to match."""

    def __init__(self, env, actuator_cfg: ActuatorConfig, ppo_cfg: PPOConfig, curriculum: RewardCurriculum,
                 cfg: RunnerConfig, writer_factory: Callable | None = None, device: str | torch.device = "auto"):
        self.device = resolve_device(device, env)
        self.env, self.cfg = DeviceEnv(env, self.device), cfg
        self.actuator_cfg, self.ppo_cfg, self.curriculum = actuator_cfg, ppo_cfg, curriculum
        torch.manual_seed(cfg.seed)
        np.random.seed(cfg.seed)
        self.policy = ActorCritic(actuator_cfg).to(self.device)
        n = actuator_cfg.num_joints
        shapes = {"joint_sin": (n,), "joint_cos": (n,), "joint_pos": (n,), "prev_action": (n,), "keypoint_pose": (7,), "tcp_pose": (7,)}
        self.ppo = PPO(self.policy, ppo_cfg, env.num_envs, shapes, n, seed=cfg.seed)
        self.iteration = 0
        self.global_step = 0
        self.wall_time = 0.0
        self.history: list[dict] = []
        self._obs = None
        self._writer_factory = writer_factory
        self._writer = None

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict:
        state = {
            "format": "roboseek-actuator/1",
            "robot": self.cfg.extra_config.get("robot"),
            "attention_spaces": self.cfg.extra_config.get("attention_spaces"),
            "actuator_config": self.actuator_cfg.as_dict(),
            "ppo_config": self.ppo_cfg.as_dict(),
            "ppo": self.ppo.state_dict(),
            "iteration": self.iteration,
            "global_step": self.global_step,
            "wall_time": self.wall_time,
            "history": self.history,
            "torch_rng": torch.get_rng_state(),
            "cuda_rng": torch.cuda.get_rng_state(self.device) if self.device.type == "cuda" else None,
            "numpy_rng": numpy_rng_state(),
            "git_revision": git_revision(),
            "runner_config": {k: v for k, v in self.cfg.__dict__.items()},
            "obs": self._obs,
        }
        if hasattr(self.env, "state_dict"):
            state["env_state"] = self.env.state_dict()
        return state

    def save(self, path: str | os.PathLike) -> None:
        save_atomic(self.state_dict(), path)

    def load(self, path: str | os.PathLike, resume: bool = True, state: dict | None = None) -> None:
        """Load a checkpoint (``state``: already read from ``path``); ``resume`` restores the loop
        state too (RNGs, counters, and the env's state where the env can hold it: the twin can,
        simulators start new episodes). The file is read weights-only, and its robot and network
        shape are checked against this runner's before anything is loaded."""
        state = read_checkpoint(path) if state is None else state
        check_checkpoint(state, path, robot=self.cfg.extra_config.get("robot"),
                         num_joints=self.actuator_cfg.num_joints, actuator=self.actuator_cfg)
        if resume:
            missing = [k for k in ("ppo", "iteration", "global_step", "wall_time", "history", "torch_rng", "numpy_rng")
                       if k not in state]
            if missing:
                raise ValueError(f"checkpoint {path}: field(s) {missing} missing; --resume needs a training "
                                 f"checkpoint (use --finetune-from for weights only)")
            load_weights(self.policy, checkpoint_weights(state), path)
            try:
                self.ppo.load_state_dict(state["ppo"])
            except (KeyError, RuntimeError, ValueError) as e:
                raise ValueError(f"checkpoint {path}: field 'ppo' does not fit this run ({type(e).__name__}: "
                                 f"{str(e)[:300]})") from e
            self.iteration, self.global_step = state["iteration"], state["global_step"]
            self.wall_time, self.history = state["wall_time"], state["history"]
            torch.set_rng_state(state["torch_rng"])
            if state.get("cuda_rng") is not None and self.device.type == "cuda":
                torch.cuda.set_rng_state(state["cuda_rng"], self.device)
            set_numpy_rng_state(state["numpy_rng"])
            if "env_state" in state and hasattr(self.env, "load_state_dict"):
                self.env.load_state_dict(state["env_state"])
                self._obs = tree_to(state["obs"], self.device)
        else:  # fine-tuning: weights only
            load_weights(self.policy, checkpoint_weights(state), path)

    # ------------------------------------------------------------------ the loop
    @property
    def writer(self):
        if self._writer is None and self._writer_factory is not None:
            self._writer = self._writer_factory(self.cfg.log_dir)
        return self._writer

    def _inputs(self, obs):
        return actuator_inputs(obs, self.actuator_cfg.num_joints)

    def collect(self) -> dict[str, float]:
        if self._obs is None:
            self._obs, _ = self.env.reset(seed=self.cfg.seed)
        weights = self.curriculum.weights_at(self.global_step / max(self.cfg.total_steps, 1))
        sums = {k: 0.0 for k in REWARD_TERMS}
        ep_success, ep_pos_err, reward_sum = [], [], 0.0
        for _ in range(self.ppo_cfg.num_steps):
            inputs = self._inputs(self._obs)
            actions = self.ppo.act(inputs)
            gripper = torch.full((actions.shape[0], 1), self.cfg.gripper_action, device=actions.device)
            env_actions = torch.cat([actions.clamp(-1, 1), gripper], -1)
            obs, _, terminated, truncated, info = self.env.step(env_actions)
            terminated, truncated = torch.as_tensor(terminated).bool(), torch.as_tensor(truncated).bool()
            terms, success = step_terms(info)
            reward = reach_reward(terms, weights)
            final_values = None
            if "final_observation" in info:
                final_values = self.policy.value(self._inputs(info["final_observation"]))
                done = info["_final_info"].bool()
                ep_success += success[done].tolist()
                ep_pos_err += terms["dist"][done].tolist()
            self.ppo.process_env_step(reward, terminated, truncated, final_values)
            for k in REWARD_TERMS:
                sums[k] += float(terms[k].mean())
            reward_sum += float(reward.mean())
            self._obs = obs
        self.ppo.compute_returns(self.policy.value(self._inputs(self._obs)))
        T = self.ppo_cfg.num_steps
        out = {f"reward_terms/{k}": v / T for k, v in sums.items()}
        out["reward/mean"] = reward_sum / T
        if ep_success:
            out["episode/success_rate"] = float(np.mean(ep_success))
            out["episode/final_position_error_median"] = float(np.median(ep_pos_err))
            out["episode/count"] = float(len(ep_success))
        for k, v in weights.as_dict().items():
            out[f"curriculum/{k}"] = v
        return out

    def learn(self, checkpoint_path: str | os.PathLike | None = None, on_iteration: Callable | None = None) -> dict:
        from tqdm.auto import tqdm

        steps_per_iter = self.ppo_cfg.num_steps * self.env.num_envs
        total_iters = max(1, -(-self.cfg.total_steps // steps_per_iter))
        ckpt = Path(checkpoint_path or Path(self.cfg.log_dir) / "checkpoint.pt")
        save_atomic({"actuator": self.actuator_cfg.as_dict(), "ppo": self.ppo_cfg.as_dict(),
                     "curriculum": [(f, w.as_dict()) for f, w in self.curriculum.stages],
                     "runner": {k: v for k, v in self.cfg.__dict__.items()}, "git_revision": git_revision()},
                    Path(self.cfg.log_dir) / "config.json")
        if self.cfg.total_steps <= 0:
            return {}
        bar = tqdm(total=total_iters, initial=self.iteration, disable=not self.cfg.progress, desc="PPO", unit="it")
        last = {}
        while self.iteration < total_iters:
            t0 = time.perf_counter()
            metrics = self.collect()
            metrics.update(self.ppo.update(value_only=self.iteration < self.cfg.value_warmup_iters))
            dt = time.perf_counter() - t0
            self.iteration += 1
            self.global_step += steps_per_iter
            self.wall_time += dt
            metrics["perf/steps_per_s"] = steps_per_iter / dt
            metrics["global_step"] = self.global_step
            metrics["wall_time_s"] = self.wall_time
            self.history.append(metrics)
            if self.writer is not None:
                for k, v in metrics.items():
                    self.writer.add_scalar(k, v, self.global_step)
            bar.update(1)
            bar.set_postfix(success=f"{metrics.get('episode/success_rate', float('nan')):.2f}",
                            dist=f"{metrics['reward_terms/dist']:.3f}", sps=f"{metrics['perf/steps_per_s']:.0f}")
            if on_iteration is not None:
                on_iteration(self, metrics)
            if self.iteration % self.cfg.save_every == 0 or self.iteration == total_iters:
                self.save(ckpt)
            last = metrics
        bar.close()
        if self._writer is not None:
            self._writer.flush()
        return last

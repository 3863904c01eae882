"""IKER's policy training: PPO per stage on the keypoint world with the stage's reward program.

One small MLP actor-critic per stage (IKER trains its own policies, not RoboSeek's transformer
actuator), updated by the project's PPO (``roboseek_ms.rl.ppo.PPO``: clipped losses, GAE, the
rollout storage) on rewards injected from the stage's program rather than the Reach env's terms.
Stages are trained in the program's order; each stage begins where the previous stage's trained
policy left the arm in the same scenes (the hand-off), so that a policy learns from the states it
will be handed.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import torch
import torch.nn as nn

from baselines.iker.world import StageWorld, obs_dim
from roboseek_ms.rl.ppo import PPO, PPOConfig

ACTION_DIM = 6


@dataclass(frozen=True)
class TrainConfig:
    """The training budget of one stage (env steps) and PPO's settings."""

    steps_per_stage: int = 245_760
    num_envs: int = 128
    num_steps: int = 32
    hidden: tuple[int, ...] = (128, 128)
    lr: float = 1e-3
    gamma: float = 0.95
    num_epochs: int = 8
    num_minibatches: int = 4
    init_log_std: float = -1.0
    pool: int = 512
    seed: int = 0
    workspace: dict | None = None
    """Boxes of perceived keypoints by orientation rule, replacing the world's (a test narrows them)."""

    def as_dict(self) -> dict:
        return asdict(self)


def _mlp(sizes, out, gain):
    layers = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(a, b), nn.ELU()]
    last = nn.Linear(sizes[-1], out)
    nn.init.orthogonal_(last.weight, gain)
    nn.init.zeros_(last.bias)
    return nn.Sequential(*layers, last)


class StagePolicy(nn.Module):
    """Gaussian MLP actor and MLP critic on the stage observation (the PPO policy API)."""

    def __init__(self, in_dim: int, hidden=(128, 128), init_log_std: float = -1.0):
        super().__init__()
        self.in_dim = in_dim
        self.actor = _mlp((in_dim, *hidden), ACTION_DIM, 0.01)
        self.critic = _mlp((in_dim, *hidden), 1, 1.0)
        self.log_std = nn.Parameter(torch.full((ACTION_DIM,), float(init_log_std)))

    def noisy_inputs(self, inputs):
        return inputs

    def distribution(self, mean):
        return torch.distributions.Normal(mean, self.log_std.exp().expand_as(mean))

    @torch.no_grad()
    def act(self, inputs, deterministic: bool = False):
        x = inputs["obs"]
        mean, value = self.actor(x), self.critic(x)[:, 0]
        if deterministic:
            return mean, torch.zeros_like(value), value
        d = self.distribution(mean)
        a = d.sample()
        return a, d.log_prob(a).sum(-1), value

    def evaluate(self, inputs, actions):
        x = inputs["obs"]
        d = self.distribution(self.actor(x))
        return d.log_prob(actions).sum(-1), d.entropy().sum(-1), self.critic(x)[:, 0]

    @torch.no_grad()
    def value(self, inputs):
        return self.critic(inputs["obs"])[:, 0]

    @torch.no_grad()
    def mean_action(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor(obs.float())


def train_stage(world: StageWorld, cfg: TrainConfig, policy: StagePolicy | None = None) -> tuple[StagePolicy, dict]:
    """PPO on ``world`` for ``cfg.steps_per_stage`` env steps; returns the policy and its history."""
    torch.manual_seed(cfg.seed)
    policy = policy or StagePolicy(obs_dim(len(world.stage.observe), world.n), cfg.hidden, cfg.init_log_std)
    pcfg = PPOConfig(num_steps=cfg.num_steps, num_epochs=cfg.num_epochs, num_minibatches=cfg.num_minibatches,
                     gamma=cfg.gamma, lr=cfg.lr, target_kl=0.05)
    ppo = PPO(policy, pcfg, world.num_envs, {"obs": (policy.in_dim,)}, ACTION_DIM, seed=cfg.seed)
    obs, _ = world.reset(seed=cfg.seed)
    iters = max(1, -(-cfg.steps_per_stage // (cfg.num_steps * world.num_envs)))
    history, t0 = [], time.perf_counter()
    for it in range(iters):
        rsum, dones = 0.0, []
        for _ in range(cfg.num_steps):
            a = ppo.act({"obs": obs})
            obs, r, term, trunc, info = world.step(a)
            final = policy.value({"obs": info["final_observation"]}) if "final_observation" in info else None
            ppo.process_env_step(r, term, trunc, final)
            rsum += float(r.mean())
            if "final_done" in info:
                dones += info["final_done"][info["_final_info"]].tolist()
        ppo.compute_returns(policy.value({"obs": obs}))
        stats = ppo.update()
        history.append({"iteration": it, "reward": rsum / cfg.num_steps,
                        "done_at_end": sum(dones) / len(dones) if dones else None, "action_std": stats["action_std"]})
    steps = iters * cfg.num_steps * world.num_envs
    return policy, {"env_steps": steps, "iterations": iters, "wall_s": time.perf_counter() - t0, "history": history}


@torch.no_grad()
def rollout(world: StageWorld, policy: StagePolicy | None, seed: int = 123) -> dict:
    """Every env of ``world`` for one episode of the stage from fresh starts, deterministic actions
    (``policy`` None: zero actions, the arm holds still). Returns per-env ``done_any`` (the
    stage's done predicate held at some step), the scenes, and the joint positions where done
    first held, else at the end (``q``: the next stage's starts, the hand-off)."""
    obs, info = world.reset(seed=seed)
    n = world.num_envs
    first = info["done"].clone()
    q_end = world.q.clone()
    kp = {k: v.clone() for k, v in world.kp.items()}
    frame = {k: v.clone() for k, v in world.frame.items()}
    for t in range(world.stage.max_steps):
        a = torch.zeros(n, ACTION_DIM) if policy is None else policy.mean_action(obs)
        obs, _, _, _, info = world.step(a)
        last = t == world.stage.max_steps - 1
        q_now = info["final_q"] if last else world.q
        d = info["final_done"] if last else info["done"]
        new = d & ~first
        q_end[new] = q_now[new]
        first |= d
    q_end[~first] = q_now[~first]
    return {"done_any": first, "q": q_end, "kp": kp, "frame": frame}

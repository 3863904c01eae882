"""PPO over batched envs: clipped policy and value losses, entropy bonus, advantage normalisation,
minibatches and epochs, target-KL early stop, gradient clipping.

API (after rsl_rl): ``act`` / ``process_env_step`` / ``compute_returns`` / ``update() -> dict``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn as nn

from roboseek_ms.rl.gae import compute_gae
from roboseek_ms.rl.storage import RolloutStorage


@dataclass(frozen=True)
class PPOConfig:
    num_steps: int = 32
    """Rollout length per env per iteration."""
    num_epochs: int = 4
    num_minibatches: int = 4
    gamma: float = 0.97
    lam: float = 0.95
    clip: float = 0.2
    value_clip: float = 0.2
    vf_coef: float = 0.5
    ent_coef: float = 0.0
    lr: float = 3e-4
    max_grad_norm: float = 1.0
    target_kl: float | None = 0.02
    """Stop the epochs of an update once the approximate KL exceeds this (None: never)."""
    normalize_advantages: bool = True
    critic_lr: float | None = None
    """The critic head's learning rate (None: ``lr``). Fine-tuning an imitation-trained actuator,
    whose critic was never fitted, wants a fast critic and a slow actor."""
    value_trunk_grad: bool = True
    """Whether the value loss trains the trunk the actor shares. Off for fine-tuning: a critic
    still being fitted sends large gradients through the shared trunk and undoes what the actor
    learnt (measured: a DAgger-trained Gen3 actuator, 80 % held-out success on a step's space, fell
    to 35 % after three PPO updates at lr 1e-5 with it on)."""

    def __post_init__(self):
        for name in ("num_steps", "num_epochs", "num_minibatches"):
            if getattr(self, name) < 1:
                raise ValueError(f"PPOConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not 0 < self.gamma <= 1 or not 0 <= self.lam <= 1:
            raise ValueError(f"PPOConfig: gamma in (0, 1] and lam in [0, 1], got {self.gamma}, {self.lam}")

    def as_dict(self) -> dict:
        return asdict(self)


class PPO:
    def __init__(self, policy: nn.Module, cfg: PPOConfig, num_envs: int, input_shapes: dict, action_dim: int,
                 seed: int = 0):
        self.policy = policy
        self.cfg = cfg
        critic = [p for name, p in policy.named_parameters() if name.startswith("critic")]
        rest = [p for name, p in policy.named_parameters() if not name.startswith("critic")]
        self.critic_params = critic
        if cfg.critic_lr is None:  # one group (the optimiser state of earlier checkpoints)
            self.optimizer = torch.optim.Adam(policy.parameters(), lr=cfg.lr)
        else:
            self.optimizer = torch.optim.Adam([{"params": rest, "lr": cfg.lr},
                                               {"params": critic, "lr": cfg.critic_lr}], lr=cfg.lr)
        device = next(policy.parameters()).device  # rollouts are stored where the policy computes
        self.storage = RolloutStorage(cfg.num_steps, num_envs, input_shapes, action_dim, device=device)
        self.generator = torch.Generator().manual_seed(seed)

    def act(self, inputs: dict[str, torch.Tensor]):
        self.policy.eval()
        # input noise is drawn once, stored with the step and seen again by the update: fresh
        # noise in the update would make the probability ratios noise, not policy change
        inputs = self.policy.noisy_inputs(inputs)
        actions, log_probs, values = self.policy.act(inputs)
        self._pending = (inputs, actions, log_probs, values)
        return actions

    def process_env_step(self, rewards, terminated, truncated, final_values: torch.Tensor | None = None):
        """Record the step begun by :meth:`act`. ``final_values`` [N]: V of the final observation
        for envs that just ended (read where ``truncated``; the rest is ignored)."""
        inputs, actions, log_probs, values = self._pending
        t = self.storage.step
        self.storage.add(inputs, actions, log_probs, values, rewards, terminated, truncated)
        if final_values is not None:
            self.storage.set_next_values(t, final_values)

    def compute_returns(self, last_values: torch.Tensor) -> None:
        """``last_values`` [N]: V of the observation after the last step (bootstrap)."""
        s = self.storage
        # V(s_{t+1}) is the next step's value, except after a truncation (final observation's)
        following = torch.cat([s.values[1:], last_values[None]], 0)
        next_values = torch.where(s.truncated, s.next_values, following)
        s.advantages, s.returns = compute_gae(s.rewards, s.values, next_values, s.terminated, s.truncated,
                                              self.cfg.gamma, self.cfg.lam)

    def update(self, value_only: bool = False) -> dict[str, float]:
        """One PPO update over the stored rollout. ``value_only`` fits the critic head alone (a
        warm-up after loading pre-trained weights, before the actor may move)."""
        cfg, s = self.cfg, self.storage
        self.policy.train()
        stats = {"loss/policy": 0.0, "loss/value": 0.0, "loss/entropy": 0.0, "approx_kl": 0.0, "clip_fraction": 0.0}
        n = 0
        stop = False
        for _ in range(cfg.num_epochs):
            for mb in s.minibatches(cfg.num_minibatches, self.generator):
                log_probs, entropy, values = self.policy.evaluate(mb["inputs"], mb["actions"])
                adv = mb["advantages"]
                if cfg.normalize_advantages:
                    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
                log_ratio = log_probs - mb["log_probs"]
                ratio = log_ratio.exp()
                pg = torch.max(-adv * ratio, -adv * ratio.clamp(1 - cfg.clip, 1 + cfg.clip)).mean()
                v_clipped = mb["values"] + (values - mb["values"]).clamp(-cfg.value_clip, cfg.value_clip)
                v_loss = 0.5 * torch.max((values - mb["returns"]) ** 2, (v_clipped - mb["returns"]) ** 2).mean()
                ent = entropy.mean()
                self.optimizer.zero_grad()
                if value_only or cfg.value_trunk_grad:
                    loss = cfg.vf_coef * v_loss if value_only else pg + cfg.vf_coef * v_loss - cfg.ent_coef * ent
                    loss.backward()
                else:  # the value loss trains the critic head only
                    (pg - cfg.ent_coef * ent).backward(retain_graph=True)
                    grads = torch.autograd.grad(cfg.vf_coef * v_loss, self.critic_params)
                    for p, g in zip(self.critic_params, grads):
                        p.grad = g
                if value_only:
                    for name, p in self.policy.named_parameters():
                        if not name.startswith("critic"):
                            p.grad = None
                nn.utils.clip_grad_norm_(self.policy.parameters(), cfg.max_grad_norm)
                self.optimizer.step()
                with torch.no_grad():
                    kl = ((ratio - 1) - log_ratio).mean().item()
                    stats["clip_fraction"] += ((ratio - 1).abs() > cfg.clip).float().mean().item()
                stats["loss/policy"] += pg.item()
                stats["loss/value"] += v_loss.item()
                stats["loss/entropy"] += ent.item()
                stats["approx_kl"] += kl
                n += 1
                if not value_only and cfg.target_kl is not None and kl > cfg.target_kl:
                    stop = True
                    break
            if stop:
                break
        s.clear()
        out = {k: v / max(n, 1) for k, v in stats.items()}
        out["minibatches"] = float(n)
        out["action_std"] = float(self.policy.log_std.detach().exp().mean())
        return out

    def state_dict(self) -> dict:
        return {"policy": self.policy.state_dict(), "optimizer": self.optimizer.state_dict(),
                "generator": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self.policy.load_state_dict(state["policy"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"])

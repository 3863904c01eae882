"""Rollout storage for batched on-policy learning: tensors shaped [T, N, ...]."""

from __future__ import annotations

from collections.abc import Iterator

import torch


class RolloutStorage:
    def __init__(self, num_steps: int, num_envs: int, input_shapes: dict[str, tuple[int, ...]], action_dim: int,
                 device: str | torch.device = "cpu"):
        self.T, self.N = num_steps, num_envs
        self.device = torch.device(device)
        kw = {"device": self.device}
        self.inputs = {k: torch.zeros(num_steps, num_envs, *s, **kw) for k, s in input_shapes.items()}
        self.actions = torch.zeros(num_steps, num_envs, action_dim, **kw)
        self.log_probs = torch.zeros(num_steps, num_envs, **kw)
        self.values = torch.zeros(num_steps, num_envs, **kw)
        self.next_values = torch.zeros(num_steps, num_envs, **kw)
        self.rewards = torch.zeros(num_steps, num_envs, **kw)
        self.terminated = torch.zeros(num_steps, num_envs, dtype=torch.bool, **kw)
        self.truncated = torch.zeros(num_steps, num_envs, dtype=torch.bool, **kw)
        self.advantages = torch.zeros(num_steps, num_envs, **kw)
        self.returns = torch.zeros(num_steps, num_envs, **kw)
        self.step = 0

    def add(self, inputs, actions, log_probs, values, rewards, terminated, truncated):
        t = self.step
        if t >= self.T:
            raise IndexError(f"rollout storage is full ({self.T} steps); call clear()")
        for k, v in inputs.items():
            self.inputs[k][t] = v
        self.actions[t] = actions
        self.log_probs[t] = log_probs
        self.values[t] = values
        self.rewards[t] = rewards
        self.terminated[t] = terminated
        self.truncated[t] = truncated
        self.step += 1

    def set_next_values(self, t: int, next_values: torch.Tensor) -> None:
        self.next_values[t] = next_values

    def clear(self) -> None:
        self.step = 0

    def minibatches(self, num_minibatches: int, generator: torch.Generator | None = None) -> Iterator[dict]:
        total = self.T * self.N
        if total % num_minibatches:
            raise ValueError(f"{total} samples do not split into {num_minibatches} minibatches")
        size = total // num_minibatches
        perm = torch.randperm(total, generator=generator).to(self.device)  # the generator is the CPU's
        flat = {
            "inputs": {k: v.reshape(total, *v.shape[2:]) for k, v in self.inputs.items()},
            "actions": self.actions.reshape(total, -1),
            "log_probs": self.log_probs.reshape(total),
            "values": self.values.reshape(total),
            "advantages": self.advantages.reshape(total),
            "returns": self.returns.reshape(total),
        }
        for i in range(num_minibatches):
            idx = perm[i * size : (i + 1) * size]
            yield {
                "inputs": {k: v[idx] for k, v in flat["inputs"].items()},
                **{k: flat[k][idx] for k in ("actions", "log_probs", "values", "advantages", "returns")},
            }

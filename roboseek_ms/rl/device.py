"""Where the learner's tensors live, and a wrapper that puts a batched env's tensors there.

ManiSkill's GPU vector env returns CUDA tensors and wants CUDA actions; the multi-process CPU
vector env and the kinematic twin live on the CPU. The trainer, PPO and the rollout storage work
on one device (``TrainConfig.device``; "auto" takes the env's), and :class:`DeviceEnv` moves what
the env returns to it and the actions back, so that none of them needs to know which env it
drives.
"""

from __future__ import annotations

from typing import Any

import torch

__all__ = ["DeviceEnv", "env_device", "resolve_device", "tree_to"]


def tree_to(x: Any, device: torch.device) -> Any:
    """Tensors in nested dicts / lists / tuples moved to ``device`` (anything else as is)."""
    if isinstance(x, torch.Tensor):
        return x.to(device)
    if isinstance(x, dict):
        return {k: tree_to(v, device) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return type(x)(tree_to(v, device) for v in x)
    return x


def env_device(env) -> torch.device:
    """The device a batched env's tensors live on (CPU where it does not say)."""
    dev = getattr(env, "device", None)
    return torch.device(dev) if dev is not None else torch.device("cpu")


def resolve_device(spec: str | torch.device, env=None) -> torch.device:
    """``"auto"``: the env's device; otherwise ``spec`` ("cpu", "cuda", "cuda:1", ...), which
    must exist."""
    if isinstance(spec, torch.device):
        dev = spec
    elif spec == "auto":
        dev = env_device(env) if env is not None else torch.device("cpu")
    else:
        try:
            dev = torch.device(spec)
        except RuntimeError as e:
            raise ValueError(f"--device: {spec!r} is not a torch device ({e})") from e
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError(f"--device {spec!r} needs CUDA, which torch cannot find")
    return dev


class DeviceEnv:
    """A batched env whose observations, rewards, flags and infos arrive on ``device``, and whose
    actions go to the env's own device. Everything else is the wrapped env's."""

    def __init__(self, env, device: str | torch.device):
        self.env = env
        self.device = torch.device(device)
        self.env_device = env_device(env)
        self._same = self.device == self.env_device

    def _in(self, x):
        return x if self._same else tree_to(x, self.device)

    def reset(self, *args, **kwargs):
        if not self._same and "options" in kwargs:
            kwargs["options"] = tree_to(kwargs["options"], self.env_device)
        return self._in(self.env.reset(*args, **kwargs))

    def step(self, actions):
        if isinstance(actions, torch.Tensor) and actions.device != self.env_device:
            actions = actions.to(self.env_device)
        return self._in(self.env.step(actions))

    def close(self) -> None:
        self.env.close()

    @property
    def unwrapped(self):
        return getattr(self.env, "unwrapped", self.env)

    def __getattr__(self, name: str):  # num_envs, spaces, max_episode_steps, state_dict, ...
        if name == "env":
            raise AttributeError(name)
        return getattr(self.env, name)

    def __repr__(self) -> str:
        return f"DeviceEnv({self.env!r}, device={self.device})"

"""Generalised advantage estimation with separate terminated and truncated signals."""

from __future__ import annotations

import torch


def compute_gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    next_values: torch.Tensor,
    terminated: torch.Tensor,
    truncated: torch.Tensor,
    gamma: float,
    lam: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Advantages and returns, all shaped [T, N].

    ``values[t]`` = V(s_t); ``next_values[t]`` = V(s_{t+1}) of the *true* next state: for a step
    that ended its episode by truncation that is the value of the final observation (the episode
    could have gone on), for a terminated step it is ignored (the episode is over: no bootstrap),
    otherwise it is ``values[t + 1]`` (or the bootstrap value after the last step).

        delta_t = r_t + gamma * (1 - term_t) * next_values[t] - values[t]
        A_t     = delta_t + gamma * lam * (1 - done_t) * A_{t+1},   done = term or trunc
    """
    T = rewards.shape[0]
    term = terminated.float()
    done = torch.logical_or(terminated.bool(), truncated.bool()).float()
    adv = torch.zeros_like(rewards)
    last = torch.zeros_like(rewards[0])
    for t in reversed(range(T)):
        delta = rewards[t] + gamma * (1 - term[t]) * next_values[t] - values[t]
        last = delta + gamma * lam * (1 - done[t]) * last
        adv[t] = last
    return adv, adv + values

"""How well a reward ranks a step's recorded rollouts: the area under the ROC curve of the reward
as a score for the judge's success label."""

from __future__ import annotations

import torch


def ranking_auc(scores: torch.Tensor, success: torch.Tensor) -> float:
    """P(a successful rollout's reward > a failed one's), ties counting one half (the
    Mann-Whitney U statistic over n_success * n_failure). [N] float, [N] bool -> [0, 1]; 1: every
    success ranked above every failure, 0.5: no better than chance, 0: failures first."""
    scores, success = scores.reshape(-1).double(), success.reshape(-1).bool()
    if scores.shape != success.shape:
        raise ValueError(f"scores {list(scores.shape)} and labels {list(success.shape)} differ in shape")
    pos, neg = scores[success], scores[~success]
    if len(pos) == 0 or len(neg) == 0:
        raise ValueError(f"ranking needs successful and failed rollouts, got {len(pos)} and {len(neg)}")
    diff = pos[:, None] - neg[None, :]
    return float(((diff > 0).double() + 0.5 * (diff == 0).double()).mean())

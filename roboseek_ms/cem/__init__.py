"""Attention-space optimizer: the cross-entropy method over a Gaussian N(mu, Sigma) of keypoint poses
(the space and the pose convention live in :mod:`roboseek_ms.keypoints`)."""

from roboseek_ms.cem.history import load_history, plot_history, save_history
from roboseek_ms.cem.optimizer import CEMConfig, CEMResult, cross_entropy_method

__all__ = ["CEMConfig", "CEMResult", "cross_entropy_method", "load_history", "plot_history", "save_history"]

"""Attention-space optimizer: the cross-entropy method over a Gaussian N(mu, Sigma) of keypoint poses."""

from roboseek_ms.cem.history import load_history, plot_history, save_history
from roboseek_ms.cem.optimizer import (
    DEFAULT_REF_QUAT,
    CEMConfig,
    CEMResult,
    GaussianSpace,
    cross_entropy_method,
    pose_to_pose_vector,
    pose_vector_to_pose,
)

__all__ = [
    "DEFAULT_REF_QUAT",
    "CEMConfig",
    "CEMResult",
    "GaussianSpace",
    "cross_entropy_method",
    "load_history",
    "plot_history",
    "pose_to_pose_vector",
    "pose_vector_to_pose",
    "save_history",
]

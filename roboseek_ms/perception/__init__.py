"""Perception: keypoint priors on a task camera's RGB-D image and their lifting to 3D (see
:mod:`roboseek_ms.perception.priors` for the conventions)."""

from roboseek_ms.perception.ground_truth import package_distractors, package_keypoints
from roboseek_ms.perception.priors import (
    CameraView,
    FileProvider,
    KeypointPrior,
    KeypointProposal,
    NoisyOracle,
    PerceptionError,
    lift,
    parse_points,
    pixel_index,
    pose_from_vector,
    prior_to_attention_pose,
    prior_to_attention_space,
    project,
    viewing_ray,
)

__all__ = [
    "CameraView",
    "FileProvider",
    "KeypointPrior",
    "KeypointProposal",
    "NoisyOracle",
    "PerceptionError",
    "lift",
    "package_distractors",
    "package_keypoints",
    "parse_points",
    "pixel_index",
    "pose_from_vector",
    "prior_to_attention_pose",
    "prior_to_attention_space",
    "project",
    "viewing_ray",
]

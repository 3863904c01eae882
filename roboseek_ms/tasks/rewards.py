"""Reach reward terms (the paper's, see DESIGN.md) as pure functions over batched tensors.

    r_dist = w_d1 * d + w_d2 * (1 - tanh(d / 0.3)) + w_d3 * (1 - tanh(d / 0.05))
    r_ori  = -w_ori * 2 acos(|<q_ee, q*>|)
    r_act  = -w_l2 |a|^2 - w_rate |a - a_prev|^2 - w_vel |qdot|^2
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch

from roboseek_ms.rewardgen.runtime import Quantity
from roboseek_ms.utils.geometry import quat_angle

TCP_POS = Quantity("tcp_pos", "[N, 3]", "m", "the TCP's position in the world frame (z up, the table top at z = 0)",
                   read=lambda e, _: e.agent.tcp_pose.p)
"""The TCP's position, a quantity every task's reward state (``REWARD_STATE``) offers."""


@dataclass(frozen=True)
class ReachRewardWeights:
    w_d1: float = -1.0  # on the raw distance (negative: a penalty)
    w_d2: float = 1.0  # coarse tanh kernel, 0.3 m
    w_d3: float = 2.0  # fine tanh kernel, 0.05 m
    w_ori: float = 0.5
    w_l2: float = 0.01
    w_rate: float = 0.05
    w_vel: float = 0.001

    def as_dict(self) -> dict[str, float]:
        return asdict(self)

    @property
    def max_reward(self) -> float:
        """Reward at the keypoint, at rest, with no action: the normaliser of the dense reward."""
        return self.w_d2 + self.w_d3


def position_error(tcp_pos: torch.Tensor, key_pos: torch.Tensor) -> torch.Tensor:
    """[B, 3], [B, 3] -> d [B], metres."""
    return torch.linalg.norm(tcp_pos - key_pos, dim=-1)


def tanh_kernel(d: torch.Tensor, scale: float) -> torch.Tensor:
    """1 - tanh(d / scale), in (0, 1]. [B] -> [B]."""
    return 1 - torch.tanh(d / scale)


def orientation_error(tcp_quat: torch.Tensor, key_quat: torch.Tensor) -> torch.Tensor:
    """2 acos(|<q_ee, q*>|) in [0, pi]. [B, 4], [B, 4] -> [B]."""
    return quat_angle(tcp_quat, key_quat)


def squared_norm(x: torch.Tensor) -> torch.Tensor:
    """|x|^2 over the last axis. [B, n] -> [B]."""
    return (x * x).sum(-1)


def reach_reward_terms(
    tcp_pos: torch.Tensor,
    tcp_quat: torch.Tensor,
    key_pos: torch.Tensor,
    key_quat: torch.Tensor,
    action: torch.Tensor,
    prev_action: torch.Tensor,
    qvel: torch.Tensor,
) -> dict[str, torch.Tensor]:
    """Every term unweighted, each [B]."""
    d = position_error(tcp_pos, key_pos)
    return {
        "dist": d,
        "dist_coarse": tanh_kernel(d, 0.3),
        "dist_fine": tanh_kernel(d, 0.05),
        "ori_err": orientation_error(tcp_quat, key_quat),
        "action_l2": squared_norm(action),
        "action_rate": squared_norm(action - prev_action),
        "joint_vel": squared_norm(qvel),
    }


def reach_reward(terms: dict[str, torch.Tensor], w: ReachRewardWeights) -> torch.Tensor:
    """Weighted sum of :func:`reach_reward_terms`. -> [B]."""
    r_dist = w.w_d1 * terms["dist"] + w.w_d2 * terms["dist_coarse"] + w.w_d3 * terms["dist_fine"]
    r_ori = -w.w_ori * terms["ori_err"]
    r_act = -w.w_l2 * terms["action_l2"] - w.w_rate * terms["action_rate"] - w.w_vel * terms["joint_vel"]
    return r_dist + r_ori + r_act


# ---------------------------------------------------------------------- long-horizon step terms
def distance_to_points(pos: torch.Tensor, frame: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """pos [N, 3] (world), frame [N, 4, 4] (an object's pose), points [P, 3] (its surface, in its
    frame) -> [N] m from each pos to the nearest surface point: a shaped term toward what is to be
    grasped that knows nothing of any keypoint."""
    world = points[None] @ frame[:, :3, :3].transpose(1, 2) + frame[:, None, :3, 3]  # [N, P, 3]
    return torch.linalg.norm(world - pos[:, None], dim=-1).amin(-1)


def distance_to_box(p: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """p [N, 3] in a box's frame, its corners lo, hi [3] -> [N] m from p to the box (0 inside)."""
    return torch.linalg.norm(torch.maximum(lo - p, torch.zeros_like(p)) + torch.maximum(p - hi, torch.zeros_like(p)), dim=-1)

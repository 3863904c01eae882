"""Pure functions: reward terms with hand-worked numbers, quaternions, the attention space."""

import math

import pytest
import torch

from roboseek_ms.keypoints.attention import AttentionSpace
from roboseek_ms.tasks.rewards import ReachRewardWeights, reach_reward, reach_reward_terms
from roboseek_ms.utils.geometry import axis_angle_to_quat, matrix_to_quat, quat_angle, quat_mul, quat_to_matrix


def test_reward_terms_by_hand():
    # TCP 3-4-0 cm from the keypoint: d = 0.05 m; orientation turned 0.2 rad about z
    tcp_p = torch.tensor([[0.03, 0.04, 0.0]])
    key_p = torch.zeros(1, 3)
    key_q = torch.tensor([[1.0, 0.0, 0.0, 0.0]])
    tcp_q = torch.tensor([[math.cos(0.1), 0.0, 0.0, math.sin(0.1)]])
    a = torch.tensor([[0.1, -0.2, 0.3]])
    a_prev = torch.tensor([[0.0, 0.0, 0.1]])
    qd = torch.tensor([[1.0, 2.0, 0.0]])
    t = reach_reward_terms(tcp_p, tcp_q, key_p, key_q, a, a_prev, qd)
    assert float(t["dist"]) == pytest.approx(0.05, abs=1e-7)
    assert float(t["dist_coarse"]) == pytest.approx(1 - math.tanh(0.05 / 0.3), abs=1e-6)
    assert float(t["dist_fine"]) == pytest.approx(1 - math.tanh(1.0), abs=1e-6)
    assert float(t["ori_err"]) == pytest.approx(0.2, abs=1e-4)
    assert float(t["action_l2"]) == pytest.approx(0.01 + 0.04 + 0.09, abs=1e-6)
    assert float(t["action_rate"]) == pytest.approx(0.01 + 0.04 + 0.04, abs=1e-6)
    assert float(t["joint_vel"]) == pytest.approx(5.0, abs=1e-6)
    w = ReachRewardWeights(w_d1=-1.0, w_d2=1.0, w_d3=2.0, w_ori=0.5, w_l2=0.01, w_rate=0.05, w_vel=0.001)
    expected = (-1.0 * 0.05 + 1.0 * (1 - math.tanh(1 / 6)) + 2.0 * (1 - math.tanh(1.0))
                - 0.5 * 0.2 - 0.01 * 0.14 - 0.05 * 0.09 - 0.001 * 5.0)
    assert float(reach_reward(t, w)) == pytest.approx(expected, abs=1e-4)


def test_reward_is_largest_at_the_keypoint():
    w = ReachRewardWeights()
    z = torch.zeros(1, 3)
    q = torch.tensor([[1.0, 0, 0, 0]])
    at = reach_reward(reach_reward_terms(z, q, z, q, z, z, z), w)
    assert float(at) == pytest.approx(w.max_reward)
    off = reach_reward(reach_reward_terms(z + 0.01, q, z, q, z, z, z), w)
    assert float(off) < float(at)


def test_quaternion_helpers_round_trip():
    g = torch.Generator().manual_seed(0)
    q = torch.randn(100, 4, generator=g)
    q = q / q.norm(dim=-1, keepdim=True)
    q = torch.where(q[:, :1] < 0, -q, q)
    assert torch.allclose(matrix_to_quat(quat_to_matrix(q)), q, atol=1e-5)
    axis = torch.tensor([[0.0, 0.0, 1.0]])
    r = axis_angle_to_quat(axis, torch.tensor([0.3]))
    assert float(quat_angle(quat_mul(q[:1], r), q[:1])) == pytest.approx(0.3, abs=1e-5)


def test_attention_space_samples_inside_and_covers_it():
    space = AttentionSpace(center_pos=(0.4, 0.0, 0.2), half_extents=(0.1, 0.2, 0.05),
                           cone_half_angle=0.4, twist_half_range=0.5)
    g = torch.Generator().manual_seed(0)
    pos, quat = space.sample(5000, g)
    assert pos.shape == (5000, 3) and quat.shape == (5000, 4)
    assert bool(space.contains(pos, quat).all())
    span = (pos.max(0).values - pos.min(0).values) / 2
    assert torch.allclose(span, torch.tensor([0.1, 0.2, 0.05]), rtol=0.02)
    tilt = torch.acos((quat_to_matrix(quat)[:, :, 2] @ torch.tensor([0.0, 0.0, -1.0])).clamp(-1, 1))
    assert float(tilt.max()) > 0.38  # reaches the cone's edge
    # same generator seed, same samples
    p2, q2 = space.sample(5000, torch.Generator().manual_seed(0))
    assert torch.equal(pos, p2) and torch.equal(quat, q2)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(center_pos=(0, 0)), "center_pos"),
        (dict(center_pos=(0, 0, 0), half_extents=(0.1, -0.1, 0.1)), "half_extents"),
        (dict(center_pos=(0, 0, 0), center_quat=(1, 1, 0, 0)), "unit quaternion"),
        (dict(center_pos=(0, 0, 0), cone_half_angle=4.0), "cone_half_angle"),
    ],
)
def test_bad_attention_space_is_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        AttentionSpace(**kwargs)


def test_attention_space_from_dict_names_unknown_fields():
    default = AttentionSpace(center_pos=(0.4, 0, 0.2))
    s = AttentionSpace.coerce({"half_extents": [0.01, 0.02, 0.03]}, default)
    assert s.half_extents == (0.01, 0.02, 0.03) and s.center_pos == (0.4, 0, 0.2)
    with pytest.raises(ValueError, match="unknown field.*radius"):
        AttentionSpace.coerce({"radius": 1.0}, default)

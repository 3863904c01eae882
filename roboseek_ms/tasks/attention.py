"""The keypoint region that Reach samples targets from.

RoboSeek's attention space is a distribution over keypoint poses. For training the actuator the
region is uniform: a centre pose, half-extents in position (a box around the centre) and, in
orientation, a cone around the centre's approach axis (the TCP's z) plus a twist about it.
The CEM issue narrows it to a Gaussian around a perception prior.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields

import torch

from roboseek_ms.utils.geometry import axis_angle_to_quat, quat_mul, quat_to_matrix


@dataclass(frozen=True)
class AttentionSpace:
    """Uniform region of keypoint poses, in the robot base frame (metres, radians)."""

    center_pos: tuple[float, float, float]
    """Centre of the position box."""
    center_quat: tuple[float, float, float, float] = (0.0, 1.0, 0.0, 0.0)
    """Centre orientation (wxyz) of the TCP; the default points the approach axis straight down."""
    half_extents: tuple[float, float, float] = (0.1, 0.1, 0.1)
    """Half side lengths of the position box."""
    cone_half_angle: float = 0.5
    """Largest tilt of the approach axis from the centre's, radians."""
    twist_half_range: float = math.pi / 4
    """Largest rotation about the approach axis, radians."""

    def __post_init__(self):
        for name, n in (("center_pos", 3), ("center_quat", 4), ("half_extents", 3)):
            v = getattr(self, name)
            if len(v) != n or not all(math.isfinite(float(x)) for x in v):
                raise ValueError(f"AttentionSpace.{name} must be {n} finite numbers, got {v!r}")
        if any(float(h) < 0 for h in self.half_extents):
            raise ValueError(f"AttentionSpace.half_extents must be >= 0, got {self.half_extents!r}")
        norm = math.sqrt(sum(float(x) ** 2 for x in self.center_quat))
        if abs(norm - 1.0) > 1e-3:
            raise ValueError(f"AttentionSpace.center_quat must be a unit quaternion, got norm {norm:.4f}")
        if not 0 <= self.cone_half_angle <= math.pi:
            raise ValueError(f"AttentionSpace.cone_half_angle must be in [0, pi], got {self.cone_half_angle}")
        if not 0 <= self.twist_half_range <= math.pi:
            raise ValueError(f"AttentionSpace.twist_half_range must be in [0, pi], got {self.twist_half_range}")

    @classmethod
    def coerce(cls, value: AttentionSpace | Mapping | None, default: AttentionSpace) -> AttentionSpace:
        """Accept an AttentionSpace, a dict of its fields (as ``gym.make`` kwargs), or None."""
        if value is None:
            return default
        if isinstance(value, AttentionSpace):
            return value
        if isinstance(value, Mapping):
            known = {f.name for f in fields(cls)}
            unknown = set(value) - known
            if unknown:
                raise ValueError(f"attention_space: unknown field(s) {sorted(unknown)}; valid: {sorted(known)}")
            merged = {f.name: getattr(default, f.name) for f in fields(cls)}
            merged.update({k: tuple(v) if isinstance(v, list) else v for k, v in value.items()})
            return cls(**merged)
        raise TypeError(f"attention_space must be an AttentionSpace or a dict, got {type(value).__name__}")

    def sample(self, n: int, generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """n keypoint poses: positions [n, 3] and quaternions [n, 4] (wxyz), float32, on the CPU."""
        u = torch.rand(n, 3, generator=generator) * 2 - 1
        pos = torch.tensor(self.center_pos) + u * torch.tensor(self.half_extents)
        q0 = torch.tensor(self.center_quat, dtype=torch.float32).expand(n, 4)
        # tilt: uniform over the spherical cap of the cone (uniform in cos), about an axis in the
        # centre's xy plane; twist: uniform about the centre's z. Both in the centre's frame.
        cos_t = 1 - torch.rand(n, generator=generator) * (1 - math.cos(self.cone_half_angle))
        tilt = torch.acos(cos_t.clamp(-1, 1))
        phi = torch.rand(n, generator=generator) * 2 * math.pi
        tilt_axis = torch.stack([phi.cos(), phi.sin(), torch.zeros(n)], -1)
        twist = (torch.rand(n, generator=generator) * 2 - 1) * self.twist_half_range
        z = torch.tensor([0.0, 0.0, 1.0]).expand(n, 3)
        q = quat_mul(quat_mul(q0, axis_angle_to_quat(tilt_axis, tilt)), axis_angle_to_quat(z, twist))
        return pos, q / q.norm(dim=-1, keepdim=True)

    def contains(self, pos: torch.Tensor, quat: torch.Tensor, atol: float = 1e-5) -> torch.Tensor:
        """Whether poses lie in the region. [n, 3], [n, 4] -> [n] bool."""
        c = torch.tensor(self.center_pos, dtype=pos.dtype)
        in_box = ((pos - c).abs() <= torch.tensor(self.half_extents, dtype=pos.dtype) + atol).all(-1)
        z0 = quat_to_matrix(torch.tensor(self.center_quat, dtype=quat.dtype))[:, 2]
        z = quat_to_matrix(quat)[..., :, 2]
        tilt = torch.acos((z @ z0).clamp(-1, 1))
        return in_box & (tilt <= self.cone_half_angle + 1e-4)

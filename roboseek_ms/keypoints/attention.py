"""Attention spaces: RoboSeek's distributions over keypoint poses.

- :class:`AttentionSpace`, uniform: the region Reach samples the actuator's targets from, a centre
  pose, half-extents in position (a box around the centre) and, in orientation, a cone around the
  centre's approach axis (the TCP's z) plus a twist about it.
- :class:`GaussianSpace`, N(mean, cov) over pose vectors (:mod:`roboseek_ms.keypoints.pose`): what
  CEM refines per step from a perception prior (Algorithm 1).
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


# ---------------------------------------------------------------------------------- the space
def _as_float64(x, name: str) -> torch.Tensor:
    try:
        t = torch.as_tensor(x, dtype=torch.float64).detach().to("cpu").clone()
    except (TypeError, ValueError, RuntimeError) as e:
        raise ValueError(f"GaussianSpace: {name} must be numeric, got {x!r}") from e
    if not torch.isfinite(t).all():
        raise ValueError(f"GaussianSpace: {name} must be finite, got {t.tolist()}")
    return t


class GaussianSpace:
    """The attention space N(mean, cov) over D-vector keypoint poses (see the module's conventions).

    Stored as float64 CPU tensors. ``cov`` must be symmetric (to a relative 1e-6, then symmetrised)
    and positive-definite.
    """

    def __init__(self, mean, cov):
        mean = _as_float64(mean, "mean")
        cov = _as_float64(cov, "cov")
        if mean.ndim != 1 or mean.numel() == 0:
            raise ValueError(f"GaussianSpace: mean must be a [D] vector, got shape {list(mean.shape)}")
        d = mean.numel()
        if cov.shape != (d, d):
            raise ValueError(f"GaussianSpace: cov must be [D, D] = [{d}, {d}] for a mean of D={d}, "
                             f"got shape {list(cov.shape)}")
        asym = (cov - cov.T).abs().max().item()
        scale = cov.abs().max().item()
        if asym > 1e-6 * scale:
            raise ValueError(f"GaussianSpace: cov must be symmetric, max |cov - cov^T| = {asym:.3g} "
                             f"(max |cov| = {scale:.3g})")
        cov = (cov + cov.T) / 2
        chol, info = torch.linalg.cholesky_ex(cov)
        if info.item() != 0:
            eig = torch.linalg.eigvalsh(cov).min().item()
            raise ValueError(f"GaussianSpace: cov must be positive-definite, its smallest eigenvalue is {eig:.3g}")
        self.mean, self.cov, self._chol = mean, cov, chol

    @classmethod
    def diagonal(cls, mean, std) -> GaussianSpace:
        """N(mean, diag(std**2)); ``std`` a number or one per dimension."""
        mean = _as_float64(mean, "mean")
        std = _as_float64(std, "std")
        if mean.ndim != 1 or std.ndim > 1 or (std.ndim == 1 and std.shape != mean.shape):
            raise ValueError(f"GaussianSpace.diagonal: std must be a number or [D={mean.numel()}] values, "
                             f"got shape {list(std.shape)} for a mean of shape {list(mean.shape)}")
        std = std.expand(mean.shape)
        if (std <= 0).any():
            raise ValueError(f"GaussianSpace: std must be > 0, got {std.tolist()}")
        return cls(mean, torch.diag(std**2))

    @property
    def dim(self) -> int:
        return self.mean.numel()

    @property
    def std(self) -> torch.Tensor:
        """Per-dimension standard deviations, sqrt(diag(cov))."""
        return self.cov.diagonal().sqrt()

    def cov_norm(self) -> float:
        """||cov||, Frobenius (the stop rule's norm)."""
        return torch.linalg.matrix_norm(self.cov, ord="fro").item()

    def sample(self, m: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """m draws, [m, D] float64 on the CPU: mean + L z with cov = L L^T, z ~ N(0, I)."""
        z = torch.randn(m, self.dim, generator=generator, dtype=torch.float64)
        return self.mean + z @ self._chol.T

    def to_dict(self) -> dict:
        return {"mean": self.mean.tolist(), "cov": self.cov.tolist()}

    @classmethod
    def from_dict(cls, d: Mapping) -> GaussianSpace:
        missing = {"mean", "cov"} - set(d)
        if missing:
            raise ValueError(f"GaussianSpace.from_dict: missing field(s) {sorted(missing)}")
        return cls(d["mean"], d["cov"])

    def __repr__(self) -> str:
        return f"GaussianSpace(mean={[round(v, 5) for v in self.mean.tolist()]}, std={[f'{v:.3g}' for v in self.std.tolist()]})"

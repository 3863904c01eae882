"""Pure batched predicates over simulator quantities (the judge's and the sim world's rewards'):
points inside a container, the fraction of a fill inside, the spilled part, an upright pose.

Every function takes torch tensors with a leading env dimension ``N`` and returns tensors; none
reads an env, so each can be tested on scripted states (tasks.md, 5.2, item 3).
"""

from __future__ import annotations

import math

import torch

from roboseek_ms.utils.geometry import quat_to_matrix


def to_frame(points: torch.Tensor, frame_pos: torch.Tensor, frame_quat: torch.Tensor) -> torch.Tensor:
    """``points`` [N, K, 3] (world) in the frames (pos [N, 3], quat [N, 4] wxyz) -> [N, K, 3]."""
    R = quat_to_matrix(frame_quat.to(points.dtype))  # [N, 3, 3], columns the frame's axes
    return (points - frame_pos.to(points.dtype)[:, None]) @ R


def points_in_cylinder(points: torch.Tensor, frame_pos: torch.Tensor, frame_quat: torch.Tensor, radius,
                       z_lo, z_hi) -> torch.Tensor:
    """[N, K] bool: the points [N, K, 3] lie in the upright cylinder of the frame (pos [N, 3], quat
    [N, 4]): within ``radius`` of its z axis and between ``z_lo`` and ``z_hi`` along it (scalars or
    [N])."""
    local = to_frame(points, frame_pos, frame_quat)
    radius, z_lo, z_hi = (torch.as_tensor(v, dtype=points.dtype, device=points.device).reshape(-1, 1)
                          for v in (radius, z_lo, z_hi))
    rad = torch.linalg.norm(local[..., :2], dim=-1)
    return (rad < radius) & (local[..., 2] > z_lo) & (local[..., 2] < z_hi)


def points_in_box(points: torch.Tensor, frame_pos: torch.Tensor, frame_quat: torch.Tensor, lo, hi) -> torch.Tensor:
    """[N, K] bool: the points [N, K, 3] lie in the box ``lo`` .. ``hi`` ([3] or [N, 3]) of the frame."""
    local = to_frame(points, frame_pos, frame_quat)
    lo = torch.as_tensor(lo, dtype=points.dtype, device=points.device).reshape(-1, 1, 3)
    hi = torch.as_tensor(hi, dtype=points.dtype, device=points.device).reshape(-1, 1, 3)
    return ((local > lo) & (local < hi)).all(-1)


def fraction(mask: torch.Tensor) -> torch.Tensor:
    """[N] float: the share of True in each row of ``mask`` [N, K] (0 for K = 0)."""
    if mask.shape[-1] == 0:
        return torch.zeros(mask.shape[0], device=mask.device)
    return mask.float().mean(-1)


def spilled(*inside: torch.Tensor) -> torch.Tensor:
    """[N, K] bool: in none of the containers (each an [N, K] bool mask of the points inside it)."""
    if not inside:
        raise ValueError("spilled: give at least one container's mask")
    out = torch.zeros_like(inside[0], dtype=torch.bool)
    for m in inside:
        out |= m.bool()
    return ~out


def tilt(quat: torch.Tensor) -> torch.Tensor:
    """[N] rad between the frame's z axis (quat [N, 4] wxyz) and the world's up."""
    z = quat_to_matrix(quat)[..., :, 2]
    return torch.arccos(z[..., 2].clamp(-1.0, 1.0))


def upright(quat: torch.Tensor, max_tilt: float) -> torch.Tensor:
    """[N] bool: the frame's z axis within ``max_tilt`` rad of the world's up."""
    return tilt(quat) <= max_tilt


def over_disc(point: torch.Tensor, centre: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(horizontal distance [N], height [N]) of ``point`` [N, 3] from a disc's ``centre`` [N, 3]."""
    d = point - centre
    return torch.linalg.norm(d[:, :2], dim=-1), d[:, 2]


def on_disc(point: torch.Tensor, centre: torch.Tensor, radius, margin: float, height: float,
            below: float = 0.02) -> torch.Tensor:
    """[N] bool: ``point`` lies over a disc (a plate) of ``radius`` less ``margin`` (m inside its
    rim), at most ``height`` above its centre and at most ``below`` under it."""
    r, dz = over_disc(point, centre)
    return (r <= radius - margin) & (dz <= height) & (dz >= -below)


def to_disc(point: torch.Tensor, centre: torch.Tensor, radius, margin: float) -> torch.Tensor:
    """[N] m from ``point`` to the disc of ``radius`` less ``margin``, horizontally (0 over it)."""
    r, _ = over_disc(point, centre)
    return (r - (radius - margin)).clamp(min=0.0)


# ------------------------------------------------------------------ coverage (Barbecue's "oil")
def segment_bins(x0, x1, y, z, length: float = 0.01) -> torch.Tensor:
    """[B, 3]: the centres of bins at most ``length`` m long along x over each segment ``x0[s]`` ..
    ``x1[s]`` at ``y[s]`` and height ``z[s]`` (a stick's food section in its object's frame),
    segment after segment; each segment gets ceil(span / length) bins of equal length."""
    x0, x1, y, z = (torch.as_tensor(v, dtype=torch.float32).reshape(-1) for v in (x0, x1, y, z))
    out = []
    for a, b, yy, zz in zip(x0.tolist(), x1.tolist(), y.tolist(), z.tolist()):
        if not b > a:
            raise ValueError(f"segment_bins: a segment must run toward +x, got x0 {a} and x1 {b}")
        n = max(1, int(math.ceil((b - a) / length - 1e-6)))
        xs = a + (b - a) * (torch.arange(n, dtype=torch.float32) + 0.5) / n
        out.append(torch.stack([xs, torch.full_like(xs, yy), torch.full_like(xs, zz)], -1))
    return torch.cat(out, 0) if out else torch.zeros(0, 3)


def under_face(points: torch.Tensor, face: torch.Tensor, above: float, below: float = 0.0) -> torch.Tensor:
    """[N, K] bool: the points [N, K, 3] lie under the planar convex polygon ``face`` [N, F, 3]
    (its vertices in order, either winding; world) in xy, with the face at most ``above`` m over
    each point and at most ``below`` m under it (the face's own height above the point's xy, so a
    tilted face counts where it is low). A face seen edge-on (vertical) covers nothing."""
    e = face.roll(-1, dims=1) - face  # [N, F, 3] edges
    d = points[:, :, None, :2] - face[:, None, :, :2]  # [N, K, F, 2]
    cross = e[:, None, :, 0] * d[..., 1] - e[:, None, :, 1] * d[..., 0]  # [N, K, F]
    inside = (cross >= 0).all(-1) | (cross <= 0).all(-1)
    n = torch.cross(face[:, 1] - face[:, 0], face[:, 2] - face[:, 0], dim=-1)  # [N, 3] the face's normal
    nz = n[:, 2:3]
    flat = nz.abs() > 1e-9 * torch.linalg.norm(n, dim=-1, keepdim=True).clamp(min=1e-12)
    v0 = face[:, :1]  # [N, 1, 3]
    z = v0[..., 2] - (n[:, None, 0] * (points[..., 0] - v0[..., 0]) + n[:, None, 1] * (points[..., 1] - v0[..., 1])) \
        / torch.where(flat, nz, torch.ones_like(nz))
    gap = z - points[..., 2]
    return inside & flat & (gap <= above) & (gap >= -below)


def coverage(oiled: torch.Tensor) -> torch.Tensor:
    """[N] float: the share of bins oiled (``oiled`` [N, B] bool, what :func:`under_face` has hit
    so far, or-ed over the episode)."""
    return fraction(oiled)


# ------------------------------------------------------------------ a spoon's load (Scoop Cereal)
def points_in_spoon(points: torch.Tensor, frame_pos: torch.Tensor, frame_quat: torch.Tensor, center, half_axes,
                    z_lo, z_hi) -> torch.Tensor:
    """[N, K] bool: the points [N, K, 3] lie in a spoon's bowl, the elliptic cylinder of the spoon's
    frame (pos [N, 3], quat [N, 4]) about ``center`` ([3], the bowl's middle on its bottom) with
    half-axes ``half_axes`` (along the frame's x, y) and between ``z_lo`` and ``z_hi`` over the
    centre along the frame's z."""
    local = to_frame(points, frame_pos, frame_quat)
    c = torch.as_tensor(center, dtype=points.dtype, device=points.device).reshape(-1, 1, 3)
    a, b = (float(v) for v in half_axes)
    d = local - c
    inside = (d[..., 0] / a) ** 2 + (d[..., 1] / b) ** 2 < 1.0
    return inside & (d[..., 2] > float(z_lo)) & (d[..., 2] < float(z_hi))


def count(mask: torch.Tensor) -> torch.Tensor:
    """[N] long: how many True in each row of ``mask`` [N, K]."""
    return mask.long().sum(-1)

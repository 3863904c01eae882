"""One pose convention for keypoints as vectors: ``[x, y, z]`` or ``[x, y, z, rx, ry, rz]``.

Positions are metres in the robot base frame; ``r`` is a rotation vector (axis * angle, radians)
relative to a reference quaternion, in the reference's own frame: ``q = q_ref * exp(r)``, the
convention of :class:`~roboseek_ms.keypoints.attention.AttentionSpace`'s tilt and twist.
Quaternions are wxyz. CEM's :class:`~roboseek_ms.keypoints.attention.GaussianSpace` is over these vectors.
"""

from __future__ import annotations

import torch

from roboseek_ms.utils.geometry import quat_mul

DEFAULT_REF_QUAT = (0.0, 1.0, 0.0, 0.0)
"""The reference orientation (wxyz) when none is given: the TCP's approach axis straight down, as
:class:`~roboseek_ms.keypoints.attention.AttentionSpace`'s default centre."""



# ---------------------------------------------------------------------------- pose conversion
def _rotvec_to_quat(r: torch.Tensor) -> torch.Tensor:
    theta = r.norm(dim=-1, keepdim=True)
    small = theta < 1e-8
    safe = torch.where(small, torch.ones_like(theta), theta)
    # sin(theta/2)/theta, -> 1/2 - theta^2/48 for tiny angles
    k = torch.where(small, 0.5 - theta**2 / 48, torch.sin(safe / 2) / safe)
    return torch.cat([torch.cos(theta / 2), r * k], -1)


def _quat_to_rotvec(q: torch.Tensor) -> torch.Tensor:
    q = torch.where(q[..., :1] < 0, -q, q)  # the short way round: angle in [0, pi]
    w, v = q[..., :1], q[..., 1:]
    s = v.norm(dim=-1, keepdim=True)
    theta = 2 * torch.atan2(s, w)
    small = s < 1e-8
    safe = torch.where(small, torch.ones_like(s), s)
    k = torch.where(small, 2 / w.clamp_min(1e-12), theta / safe)
    return v * k


def _conj(q: torch.Tensor) -> torch.Tensor:
    return q * torch.tensor([1.0, -1.0, -1.0, -1.0], dtype=q.dtype, device=q.device)


def _ref(ref_quat, n: int, like: torch.Tensor) -> torch.Tensor:
    ref = torch.as_tensor(ref_quat, dtype=like.dtype, device=like.device)
    if ref.shape[-1] != 4 or ref.ndim > 2 or (ref.ndim == 2 and ref.shape[0] not in (1, n)):
        raise ValueError(f"ref_quat must be [4] or [N={n}, 4] (wxyz), got shape {list(ref.shape)}")
    ref = ref / ref.norm(dim=-1, keepdim=True)
    return ref.expand(n, 4)


def pose_vector_to_pose(vec: torch.Tensor, ref_quat=DEFAULT_REF_QUAT) -> tuple[torch.Tensor, torch.Tensor]:
    """D-vectors -> poses. ``vec`` [N, 3] (positions; quat = ref) or [N, 6] (positions and a rotation
    vector r: quat = ref * exp(r)); a single [D] vector is taken as N=1. ``ref_quat`` [4] or [N, 4],
    wxyz. Returns positions [N, 3] and unit quaternions [N, 4] (wxyz), in ``vec``'s dtype and device."""
    vec = torch.as_tensor(vec)
    if not vec.is_floating_point():
        vec = vec.to(torch.get_default_dtype())
    if vec.ndim == 1:
        vec = vec[None]
    if vec.ndim != 2 or vec.shape[-1] not in (3, 6):
        raise ValueError(f"pose vectors must be [N, 3] or [N, 6], got shape {list(vec.shape)}")
    n = vec.shape[0]
    ref = _ref(ref_quat, n, vec)
    pos = vec[:, :3]
    if vec.shape[-1] == 3:
        return pos.clone(), ref.clone()
    q = quat_mul(ref, _rotvec_to_quat(vec[:, 3:]))
    return pos.clone(), q / q.norm(dim=-1, keepdim=True)


def pose_to_pose_vector(pos: torch.Tensor, quat: torch.Tensor | None = None,
                        ref_quat=DEFAULT_REF_QUAT) -> torch.Tensor:
    """Poses -> D-vectors, the inverse of :func:`pose_vector_to_pose`. ``pos`` [N, 3]; without
    ``quat`` the vectors are positions only ([N, 3]); with ``quat`` [N, 4] (wxyz) they are
    ``[pos, r]`` ([N, 6]) with r = log(ref^-1 * quat), |r| <= pi."""
    pos = torch.as_tensor(pos)
    if not pos.is_floating_point():
        pos = pos.to(torch.get_default_dtype())
    if pos.ndim == 1:
        pos = pos[None]
    if pos.ndim != 2 or pos.shape[-1] != 3:
        raise ValueError(f"positions must be [N, 3], got shape {list(pos.shape)}")
    if quat is None:
        return pos.clone()
    quat = torch.as_tensor(quat, dtype=pos.dtype, device=pos.device)
    if quat.ndim == 1:
        quat = quat[None]
    if quat.shape != (pos.shape[0], 4):
        raise ValueError(f"quaternions must be [N={pos.shape[0]}, 4] (wxyz), got shape {list(quat.shape)}")
    ref = _ref(ref_quat, pos.shape[0], pos)
    dq = quat_mul(_conj(ref), quat / quat.norm(dim=-1, keepdim=True))
    return torch.cat([pos, _quat_to_rotvec(dq)], -1)

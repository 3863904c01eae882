"""Batched forward kinematics and damped-least-squares IK over a chain of :class:`JointFact`.

Pure torch, no simulator: used to check the simulated robots against the facts, to script
reference motions (the demo, tests) and, later, as a kinematic twin for fast pre-training.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from roboseek_ms.agents.facts import JointFact


def rpy_to_matrix(rpy: torch.Tensor) -> torch.Tensor:
    """URDF fixed-axis roll/pitch/yaw -> rotation, ``R = Rz(y) Ry(p) Rx(r)``. rpy: [..., 3]."""
    r, p, y = rpy.unbind(-1)
    cr, sr, cp, sp, cy, sy = r.cos(), r.sin(), p.cos(), p.sin(), y.cos(), y.sin()
    row0 = torch.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1)
    row1 = torch.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1)
    row2 = torch.stack([-sp, cp * sr, cp * cr], -1)
    return torch.stack([row0, row1, row2], -2)


def axis_angle_to_matrix(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues. axis: [3] unit, angle: [B] -> [B, 3, 3]."""
    k = axis / axis.norm()
    kx = torch.zeros(3, 3, dtype=angle.dtype, device=angle.device)
    kx[0, 1], kx[0, 2], kx[1, 0], kx[1, 2], kx[2, 0], kx[2, 1] = -k[2], k[1], k[2], -k[0], -k[1], k[0]
    eye = torch.eye(3, dtype=angle.dtype, device=angle.device)
    s, c = angle.sin()[:, None, None], angle.cos()[:, None, None]
    return eye + s * kx + (1 - c) * (kx @ kx)


def homogeneous(rot: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
    out = torch.zeros(*rot.shape[:-2], 4, 4, dtype=rot.dtype, device=rot.device)
    out[..., :3, :3] = rot
    out[..., :3, 3] = pos
    out[..., 3, 3] = 1.0
    return out


class KinematicChain:
    """A serial chain from ``root`` to ``tip`` built from joint facts.

    ``q`` holds one value per movable joint of the chain, in chain order.
    """

    def __init__(self, joints: Sequence[JointFact], tip: str, dtype: torch.dtype = torch.float64):
        by_child = {j.child: j for j in joints}
        if tip not in by_child:
            raise KeyError(f"link {tip!r} is no joint's child; links: {sorted(by_child)}")
        chain: list[JointFact] = []
        link = tip
        while link in by_child:
            chain.append(by_child[link])
            link = by_child[link].parent
        self.root = link
        self.tip = tip
        self.joints = tuple(reversed(chain))
        self.movable = tuple(j for j in self.joints if j.type != "fixed")
        self.dof = len(self.movable)
        self.dtype = dtype
        self._origins = [
            homogeneous(
                rpy_to_matrix(torch.tensor(j.origin_rpy, dtype=dtype)),
                torch.tensor(j.origin_xyz, dtype=dtype),
            )
            for j in self.joints
        ]
        self._axes = [
            torch.tensor(j.axis, dtype=dtype) if j.axis is not None else None for j in self.joints
        ]

    @property
    def joint_names(self) -> list[str]:
        return [j.name for j in self.movable]

    def forward(self, q: torch.Tensor, all_links: bool = False):
        """q: [B, dof] -> pose of ``tip`` in the root frame, [B, 4, 4] (or a dict of every link)."""
        q = q.to(self.dtype)
        b = q.shape[0]
        t = torch.eye(4, dtype=self.dtype, device=q.device).expand(b, 4, 4)
        links = {self.root: t}
        k = 0
        for joint, origin, axis in zip(self.joints, self._origins, self._axes):
            t = t @ origin.to(q.device)
            if joint.type in ("revolute", "continuous"):
                rot = axis_angle_to_matrix(axis.to(q.device), q[:, k])
                t = t @ homogeneous(rot, torch.zeros(b, 3, dtype=self.dtype, device=q.device))
                k += 1
            elif joint.type == "prismatic":
                eye = torch.eye(3, dtype=self.dtype, device=q.device).expand(b, 3, 3)
                t = t @ homogeneous(eye, axis.to(q.device)[None] * q[:, k : k + 1])
                k += 1
            links[joint.child] = t
        return links if all_links else t

    def jacobian(self, q: torch.Tensor, tip_offset: torch.Tensor | None = None) -> torch.Tensor:
        """Geometric Jacobian [B, 6, dof] (linear rows first) of the tip (plus an optional fixed
        offset transform [4, 4] after the tip), by central differences of the pose."""
        eps = 1e-6
        q = q.to(self.dtype)
        b = q.shape[0]
        dq = torch.eye(self.dof, dtype=self.dtype, device=q.device) * eps
        qq = torch.cat([q[:, None] + dq[None], q[:, None] - dq[None]], 1).reshape(-1, self.dof)
        t = self.forward(qq)
        if tip_offset is not None:
            t = t @ tip_offset.to(t)
        t = t.reshape(b, 2, self.dof, 4, 4)
        tp, tm = t[:, 0], t[:, 1]
        jv = (tp[..., :3, 3] - tm[..., :3, 3]) / (2 * eps)
        # angular velocity from dR R^T (skew part)
        dr = (tp[..., :3, :3] - tm[..., :3, :3]) / (2 * eps)
        r0 = (tp[..., :3, :3] + tm[..., :3, :3]) / 2
        w = dr @ r0.transpose(-1, -2)
        jw = torch.stack([w[..., 2, 1], w[..., 0, 2], w[..., 1, 0]], -1)
        return torch.cat([jv, jw], -1).transpose(-1, -2)


def rotation_error(r_cur: torch.Tensor, r_goal: torch.Tensor) -> torch.Tensor:
    """Axis-angle vector [B, 3] that turns r_cur into r_goal (in the world frame)."""
    r = r_goal @ r_cur.transpose(-1, -2)
    cos = ((r.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1.0, 1.0)
    angle = torch.acos(cos)
    v = torch.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1)
    s = torch.sin(angle)
    scale = torch.where(s.abs() > 1e-6, angle / (2 * s.clamp_min(1e-12)), torch.full_like(s, 0.5))
    out = v * scale[:, None]
    # near pi: fall back to the axis from the symmetric part
    near_pi = angle > 3.0
    if near_pi.any():
        sym = (r[near_pi] + torch.eye(3, dtype=r.dtype, device=r.device)) / 2
        idx = sym.diagonal(dim1=-2, dim2=-1).argmax(-1)
        axis = sym[torch.arange(len(idx)), idx]
        axis = axis / axis.norm(dim=-1, keepdim=True)
        out[near_pi] = axis * angle[near_pi, None]
    return out


def solve_ik(
    chain: KinematicChain,
    goal: torch.Tensor,
    q0: torch.Tensor,
    lower: torch.Tensor,
    upper: torch.Tensor,
    tip_offset: torch.Tensor | None = None,
    iters: int = 200,
    damping: float = 0.05,
    rot_weight: float = 0.3,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Batched damped-least-squares IK.

    goal: [B, 4, 4] target tip pose in the root frame; q0: [B, dof] start. Returns
    ``(q, position_error [B], rotation_error [B])``. Stops early once every error is below 1e-7.
    """
    q = q0.to(chain.dtype).clone()
    goal = goal.to(chain.dtype)
    lower, upper = lower.to(q), upper.to(q)
    eye = torch.eye(6, dtype=q.dtype, device=q.device)
    w = torch.tensor([1, 1, 1, rot_weight, rot_weight, rot_weight], dtype=q.dtype, device=q.device)
    for i in range(iters):
        t = chain.forward(q)
        if tip_offset is not None:
            t = t @ tip_offset.to(t)
        e = torch.cat([goal[:, :3, 3] - t[:, :3, 3], rotation_error(t[:, :3, :3], goal[:, :3, :3])], -1)
        e = e * w
        if i % 5 == 4 and float(e.abs().amax()) < 1e-7:  # every one has converged
            break
        j = chain.jacobian(q, tip_offset) * w[None, :, None]
        jt = j.transpose(-1, -2)
        dq = (jt @ torch.linalg.solve(j @ jt + damping**2 * eye, e[..., None]))[..., 0]
        q = torch.minimum(torch.maximum(q + dq.clamp(-0.3, 0.3), lower), upper)
    t = chain.forward(q)
    if tip_offset is not None:
        t = t @ tip_offset.to(t)
    pos_err = (goal[:, :3, 3] - t[:, :3, 3]).norm(dim=-1)
    rot_err = rotation_error(t[:, :3, :3], goal[:, :3, :3]).norm(dim=-1)
    return q, pos_err, rot_err

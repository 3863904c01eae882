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


def skew(axis: torch.Tensor) -> torch.Tensor:
    """The cross-product matrix [3, 3] of the unit vector along ``axis`` [3]."""
    k = axis / axis.norm()
    kx = torch.zeros(3, 3, dtype=axis.dtype, device=axis.device)
    kx[0, 1], kx[0, 2], kx[1, 0], kx[1, 2], kx[2, 0], kx[2, 1] = -k[2], k[1], k[2], -k[0], -k[1], k[0]
    return kx


def axis_angle_to_matrix(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues. axis: [3] unit, angle: [B] -> [B, 3, 3]."""
    kx = skew(axis.to(angle.dtype))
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
        self._fk = None
        self._rev = None
        self._revolute_only = all(j.type in ("revolute", "continuous", "fixed") for j in self.joints)

    @property
    def joint_names(self) -> list[str]:
        return [j.name for j in self.movable]

    def forward(self, q: torch.Tensor, all_links: bool = False):
        """q: [B, dof] -> pose of ``tip`` in the root frame, [B, 4, 4] (or a dict of every link).

        Rotation and position are carried apart, with each revolute joint's Rodrigues terms
        precomputed: the IK solves of the executor call this hundreds of times a step on small
        batches, where the cost is the number of tensor operations, not their size."""
        q = q.to(self.dtype)
        if not all_links and self._revolute_only:
            rot, pos, _ = self._revolute_pass(q)
            return homogeneous(rot, pos)
        b = q.shape[0]
        if self._fk is None or self._fk[0] != q.device:
            self._fk = (q.device, self._fk_terms(q.device))
        rot = torch.eye(3, dtype=self.dtype, device=q.device).expand(b, 3, 3)
        pos = torch.zeros(b, 3, dtype=self.dtype, device=q.device)
        links = {self.root: homogeneous(rot, pos)} if all_links else None
        k = 0
        for child, kind, r_o, p_o, terms in self._fk[1]:
            pos = pos + (rot @ p_o)[..., 0]
            rot = rot @ r_o
            if kind == "revolute":
                eye, kx, kx2 = terms
                qk = q[:, k, None, None]
                rot = rot @ (eye + qk.sin() * kx + (1 - qk.cos()) * kx2)
                k += 1
            elif kind == "prismatic":
                pos = pos + (rot @ terms)[..., 0] * q[:, k : k + 1]
                k += 1
            if all_links:
                links[child] = homogeneous(rot, pos)
        return links if all_links else homogeneous(rot, pos)

    def _fk_terms(self, device):
        out = []
        for joint, origin, axis in zip(self.joints, self._origins, self._axes):
            r_o, p_o = origin[:3, :3].to(device), origin[:3, 3:].to(device)  # p_o: a column [3, 1]
            kind, terms = "fixed", None
            if joint.type in ("revolute", "continuous"):
                kx = skew(axis.to(device))
                kind, terms = "revolute", (torch.eye(3, dtype=self.dtype, device=device), kx, kx @ kx)
            elif joint.type == "prismatic":
                kind, terms = "prismatic", axis.to(device)[:, None]
            out.append((joint.child, kind, r_o, p_o, terms))
        return out

    def forward_jacobian(self, q: torch.Tensor, tip_offset: torch.Tensor | None = None
                         ) -> tuple[torch.Tensor, torch.Tensor]:
        """The tip's pose [B, 4, 4] (after ``tip_offset``, a fixed [4, 4] transform) and its
        geometric Jacobian [B, 6, dof] (linear rows first, root frame) at ``q``. A chain of
        revolute joints gets the Jacobian in closed form from the same pass (column i: the
        world axis z_i, and z_i x (tip - o_i) for the linear rows); others by central
        differences (:meth:`jacobian_numeric`)."""
        q = q.to(self.dtype)
        if not self._revolute_only:
            t = self.forward(q)
            if tip_offset is not None:
                t = t @ tip_offset.to(t)
            return t, self.jacobian_numeric(q, tip_offset)
        rot, pos, (axes, origins) = self._revolute_pass(q, frames=True)
        if tip_offset is not None:
            off = tip_offset.to(rot)
            pos = pos + (rot @ off[:3, 3:])[..., 0]
            rot = rot @ off[:3, :3]
        jv = torch.linalg.cross(axes, pos[:, None] - origins, dim=-1)
        return homogeneous(rot, pos), torch.cat([jv, axes], -1).transpose(-1, -2)

    def jacobian(self, q: torch.Tensor, tip_offset: torch.Tensor | None = None) -> torch.Tensor:
        """Geometric Jacobian [B, 6, dof] (linear rows first) of the tip (plus an optional fixed
        offset transform [4, 4] after the tip); see :meth:`forward_jacobian`."""
        return self.forward_jacobian(q, tip_offset)[1]

    def jacobian_numeric(self, q: torch.Tensor, tip_offset: torch.Tensor | None = None) -> torch.Tensor:
        """The Jacobian by central differences of the pose (any joint types; the reference the
        closed form is tested against)."""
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

    def _revolute_pass(self, q: torch.Tensor, frames: bool = False):
        """Tip rotation [B, 3, 3] and position [B, 3] of a chain whose movable joints are all
        revolute, with the fixed joints folded into constants and every joint's rotation made at
        once; ``frames``: also each joint's world axis and origin, [B, dof, 3] each."""
        if self._rev is None or self._rev[0] != q.device:
            self._rev = (q.device, self._revolute_terms(q.device))
        rc, pc, rck, eye, kx, kx2, rt, pt = self._rev[1]
        s, c = q.sin()[..., None, None], q.cos()[..., None, None]
        a = rc @ (eye + s * kx + (1 - c) * kx2)  # [B, dof, 3, 3]: origin, then the joint's turn
        b = q.shape[0]
        r = torch.eye(3, dtype=q.dtype, device=q.device).expand(b, 3, 3)
        before = []
        for i in range(self.dof):
            before.append(r)
            r = r @ a[:, i]
        r_before = torch.stack(before, 1)  # [B, dof, 3, 3]: the frame each joint's origin turns in
        origins = (r_before @ pc).squeeze(-1).cumsum(1)  # the joints' origins [B, dof, 3]
        pos = origins[:, -1] + (r @ pt)[..., 0]
        rot = r @ rt
        if not frames:
            return rot, pos, None
        return rot, pos, ((r_before @ rck).squeeze(-1), origins)

    def _revolute_terms(self, device):
        """Per movable joint: the constant transform from the previous joint's moving frame to
        its own origin (fixed joints folded in), its axis terms; then the tail to the tip."""
        dt = self.dtype
        acc = torch.eye(4, dtype=dt)
        rc, pc, rck, kxs, kx2s = [], [], [], [], []
        for joint, origin, axis in zip(self.joints, self._origins, self._axes):
            acc = acc @ origin
            if joint.type == "fixed":
                continue
            k = axis / axis.norm()
            kx = skew(axis)
            rc.append(acc[:3, :3])
            pc.append(acc[:3, 3:])
            rck.append(acc[:3, :3] @ k[:, None])
            kxs.append(kx)
            kx2s.append(kx @ kx)
            acc = torch.eye(4, dtype=dt)
        out = (torch.stack(rc), torch.stack(pc), torch.stack(rck), torch.eye(3, dtype=dt), torch.stack(kxs),
               torch.stack(kx2s), acc[:3, :3], acc[:3, 3:])
        return tuple(t.to(device) for t in out)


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
        t, j = chain.forward_jacobian(q, tip_offset)
        e = torch.cat([goal[:, :3, 3] - t[:, :3, 3], rotation_error(t[:, :3, :3], goal[:, :3, :3])], -1)
        e = e * w
        if i % 5 == 4 and float(e.abs().amax()) < 1e-7:  # every one has converged
            break
        j = j * w[None, :, None]
        jt = j.transpose(-1, -2)
        dq = (jt @ torch.linalg.solve(j @ jt + damping**2 * eye, e[..., None]))[..., 0]
        q = torch.minimum(torch.maximum(q + dq.clamp(-0.3, 0.3), lower), upper)
    t = chain.forward(q)
    if tip_offset is not None:
        t = t @ tip_offset.to(t)
    pos_err = (goal[:, :3, 3] - t[:, :3, 3]).norm(dim=-1)
    rot_err = rotation_error(t[:, :3, :3], goal[:, :3, :3]).norm(dim=-1)
    return q, pos_err, rot_err

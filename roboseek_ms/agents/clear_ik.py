"""IK whose joint-space path stays clear of the table: the goal the scripted reacher steps towards
(:class:`roboseek_ms.execute.reachers.IKReacher`) and the imitation expert labels with
(:class:`roboseek_ms.rl.imitation.ObsIKExpert`, ``clear=True``), so that an actuator taught by the
expert learns the paths the reacher takes in physics.

A plain IK solve from where the arm is can land on another branch (a flipped wrist), and the
joint-space line to it sweeps the hand down through the table; the arm in physics is blocked there,
a kinematic twin is not. :meth:`ClearIK.solve` keeps the plain solution where it is valid, near, and
its path clear; otherwise it solves along the Cartesian line from the TCP and from the rest pose and
perturbed starts, and picks the valid solution nearest the arm whose path keeps every link above
the table top (z = 0, the robot base frame) and out of a dip below its two ends.
"""

from __future__ import annotations

import torch

from roboseek_ms.agents.kinematics import homogeneous, solve_ik
from roboseek_ms.agents.model import robot_model
from roboseek_ms.utils.geometry import matrix_to_quat, quat_slerp, quat_to_matrix


class ClearIK:
    JUMP = 0.5
    """rad: a plain IK solution that moves any joint further than this is checked against the
    solutions continued along the line and from other starts, and the nearest valid one wins."""

    def __init__(self, uid: str, rest_qpos: torch.Tensor):
        self.model = robot_model(uid)
        self.dof = self.model.chain.dof
        self.rest = torch.as_tensor(rest_qpos, dtype=torch.float64)[: self.dof]
        self.full_turn = (self.model.upper - self.model.lower) >= 2 * torch.pi - 1e-6

    def path_dip(self, qpos: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """[B, K]: how far (m) any link dips, on the joint-space line qpos [B, n] -> q [B, K, n],
        below the lower of its heights at the two ends, or below the table top (z = 0)."""
        chain = self.model.chain
        b, k, dof = q.shape
        ts = torch.linspace(0.0, 1.0, 9, dtype=torch.float64)
        path = qpos[:, None, None] + (q[:, :, None] - qpos[:, None, None]) * ts[None, None, :, None]
        links = chain.forward(path.reshape(-1, dof), all_links=True)
        z = torch.stack([t[:, 2, 3] for name, t in links.items() if name != chain.root], -1)
        z = z.reshape(b, k, len(ts), -1)
        floor = torch.minimum(torch.minimum(z[:, :, :1], z[:, :, -1:]), torch.zeros(()) + 1.0).clamp(min=0.0)
        return (floor - z).clamp(min=0).amax((-1, -2))

    def _unwrap(self, qpos: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """Continuous joints turned the short way round from ``qpos``."""
        d = q - qpos
        return torch.where(self.full_turn, (qpos + torch.atan2(torch.sin(d), torch.cos(d))).clamp(self.model.lower,
                                                                                                  self.model.upper), q)

    def solve(self, qpos: torch.Tensor, key_pos: torch.Tensor, key_quat: torch.Tensor):
        """qpos [B, n], the goal (base frame, wxyz) -> (q [B, n], position error [B], rotation error [B])."""
        model = self.model
        lower, upper = model.lower, model.upper
        qpos = qpos.double()
        b, dof = qpos.shape
        goal = homogeneous(quat_to_matrix(key_quat.double()), key_pos.double())
        # first the plain solve from where the arm is; kept where it is valid and its path clear
        q1, pe1, re1 = solve_ik(model.chain, goal, qpos, lower, upper, iters=100)
        q1 = self._unwrap(qpos, q1)
        # ... and where it stays near: a solve that jumps far in joint space for a short move
        # has flipped to another branch, and the flip sweeps the hand through the scene
        keep = ((pe1 < 0.003) & (re1 < 0.03) & (self.path_dip(qpos, q1[:, None])[:, 0] < 0.01)
                & ((q1 - qpos).abs().amax(-1) <= self.JUMP))
        if keep.all():
            return q1, pe1, re1
        # the rest only where the plain solve is not kept (the draws are made for every row, so a
        # row's perturbations do not depend on which other rows needed them)
        gen = torch.Generator().manual_seed(0)  # the same perturbations every solve: a trial
        # does not depend on what was solved before it
        noise = [torch.randn(b, dof, generator=gen, dtype=torch.float64) * 0.5 for _ in range(6)]
        sub = torch.nonzero(~keep)[:, 0]
        qp, kq, kp, gl = qpos[sub], key_quat[sub].double(), key_pos[sub].double(), goal[sub]
        m = len(sub)
        tcp = model.chain.forward(qp)
        p0, q0w = tcp[:, :3, 3], matrix_to_quat(tcp[:, :3, :3])
        q = qp
        for t in (0.2, 0.4, 0.6, 0.8):
            g = homogeneous(quat_to_matrix(quat_slerp(q0w, kq, t)), p0 + (kp - p0) * t)
            q, _, _ = solve_ik(model.chain, g, q, lower, upper, iters=40)
        bases = [qp] * 3 + [self.rest.expand(m, dof)] * 3
        starts = [q, self.rest.expand(m, dof)] + [(base + nz[sub]).clamp(lower, upper) for base, nz in zip(bases, noise)]
        k = len(starts)
        qs, pes, res = solve_ik(model.chain, gl.repeat_interleave(k, 0), torch.stack(starts, 1).reshape(m * k, dof),
                                lower, upper, iters=100)
        qs, pes, res = qs.reshape(m, k, dof), pes.reshape(m, k), res.reshape(m, k)
        qs = self._unwrap(qp[:, None], qs)
        qs, pes, res = (torch.cat([q1[sub, None], qs], 1), torch.cat([pe1[sub, None], pes], 1),
                        torch.cat([re1[sub, None], res], 1))
        ok = (pes < 0.003) & (res < 0.03)
        dip = self.path_dip(qp, qs)
        score = torch.where(ok, (qs - qp[:, None]).abs().sum(-1) + 100.0 * dip, 1e3 + pes * 1e3 + res * 1e2)
        best = score.argmin(1)
        sel = torch.arange(m)
        q_out, pe_out, re_out = q1.clone(), pe1.clone(), re1.clone()
        q_out[sub], pe_out[sub], re_out[sub] = qs[sel, best], pes[sel, best], res[sel, best]
        return q_out, pe_out, re_out

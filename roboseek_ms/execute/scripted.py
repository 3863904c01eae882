"""A scripted reference reacher: IK to the keypoint, then joint steps towards the solution.

Not the actuator (that is the learned transformer policy); a known-good controller for the demo,
the tests and as a yardstick. Emits normalised ``pd_joint_delta_pos`` actions.
"""

from __future__ import annotations

import torch

from roboseek_ms.agents.kinematics import homogeneous, solve_ik
from roboseek_ms.agents.model import robot_model
from roboseek_ms.utils.geometry import quat_to_matrix


class IKReachPolicy:
    def __init__(self, uid: str, delta_limit, gripper: float = 1.0, gain: float = 1.0):
        self.model = robot_model(uid)
        self.delta_limit = torch.as_tensor(delta_limit, dtype=torch.float64)
        self.gripper = gripper
        self.gain = gain
        self._key: torch.Tensor | None = None
        self._q_goal: torch.Tensor | None = None
        self.ik_position_error: torch.Tensor | None = None
        self.ik_rotation_error: torch.Tensor | None = None

    def solve(self, qpos: torch.Tensor, key_pos: torch.Tensor, key_quat: torch.Tensor) -> torch.Tensor:
        goal = homogeneous(quat_to_matrix(key_quat.double()), key_pos.double())
        q, pe, re = solve_ik(self.model.chain, goal, qpos.double(), self.model.lower, self.model.upper)
        self.ik_position_error, self.ik_rotation_error = pe, re
        return q

    def __call__(self, qpos: torch.Tensor, key_pos: torch.Tensor, key_quat: torch.Tensor) -> torch.Tensor:
        """qpos [B, dof] (arm), keypoint [B, 3] / [B, 4] in the base frame -> action [B, dof+1]."""
        key = torch.cat([key_pos, key_quat], -1).double()
        if self._key is None or self._key.shape != key.shape or not torch.allclose(self._key, key):
            self._q_goal = self.solve(qpos, key_pos, key_quat)
            self._key = key.clone()
        dq = (self._q_goal - qpos.double()) * self.gain
        a = (dq / self.delta_limit).clamp(-1, 1)
        grip = torch.full((a.shape[0], 1), self.gripper, dtype=a.dtype)
        return torch.cat([a, grip], -1).float()

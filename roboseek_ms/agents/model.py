"""Pure-torch kinematic models of the project's robots (arm joints to the TCP)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from roboseek_ms.agents import facts as F
from roboseek_ms.agents.kinematics import KinematicChain
from roboseek_ms.agents.urdf_builder import SPECS


@dataclass
class RobotModel:
    uid: str
    chain: KinematicChain  # base_link -> tcp
    lower: torch.Tensor  # [dof]
    upper: torch.Tensor  # [dof]


def robot_model(uid: str) -> RobotModel:
    if uid not in SPECS:
        raise KeyError(f"unknown robot uid {uid!r}; valid: {sorted(SPECS)}")
    spec = SPECS[uid]()
    chain = KinematicChain(spec.joints, "tcp")
    lo, hi = [], []
    for j in chain.movable:
        if j.type == "continuous":
            lo.append(-F.GEN3_CONTINUOUS_BOUND)
            hi.append(F.GEN3_CONTINUOUS_BOUND)
        else:
            lo.append(j.lower)
            hi.append(j.upper)
    return RobotModel(uid, chain, torch.tensor(lo, dtype=torch.float64), torch.tensor(hi, dtype=torch.float64))

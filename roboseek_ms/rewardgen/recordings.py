"""Recorded rollouts of a task's steps: the reward state where each rollout's step ended and the
judge's success label, what the sandbox runs generated rewards on and what scores them.

A JSON file (``roboseek reward-gen --rollouts FILE`` writes and reads it)::

    {"format": "roboseek-reward-rollouts/1", "env": ..., "robot": ..., "world": ...,
     "quantities": [names], "steps": {step: {"success": [bool] * N, "state": {key: [N values]},
     "hand_written": [N floats], "rollouts": [{"seed", "perturbation_m"}] * N}}}
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch

from roboseek_ms.utils.io import read_json, save_atomic

FORMAT = "roboseek-reward-rollouts/1"


@dataclass
class StepRollouts:
    """One step's recorded rollouts: ``state[key]`` [N, ...] (or a float for a scalar quantity)."""

    state: dict
    success: torch.Tensor
    hand_written: torch.Tensor | None = None
    """The step's hand-written reward on the same states (a reference figure)."""
    rollouts: list = field(default_factory=list)

    @property
    def num_envs(self) -> int:
        return int(self.success.shape[0])

    def __add__(self, other: "StepRollouts") -> "StepRollouts":
        state = {k: (torch.cat([v, other.state[k]]) if isinstance(v, torch.Tensor) else v) for k, v in self.state.items()}
        hw = None if self.hand_written is None or other.hand_written is None else torch.cat([self.hand_written,
                                                                                             other.hand_written])
        return StepRollouts(state, torch.cat([self.success, other.success]), hw, self.rollouts + other.rollouts)


def _json(v):
    return v.tolist() if isinstance(v, torch.Tensor) else v


def write_rollouts(path: Path, header: dict, steps: dict[str, StepRollouts]) -> Path:
    data = {"format": FORMAT, **header, "steps": {
        name: {"success": _json(r.success), "state": {k: _json(v) for k, v in r.state.items()},
               "hand_written": _json(r.hand_written), "rollouts": r.rollouts} for name, r in steps.items()}}
    save_atomic(data, Path(path))
    return Path(path)


def read_rollouts(path: Path) -> tuple[dict, dict[str, StepRollouts]]:
    """(header, {step: rollouts}); errors name the file and the field."""
    path = Path(path)
    data = read_json(path, fmt=FORMAT)
    steps = {}
    for name, d in data["steps"].items():
        state = {k: (torch.tensor(v) if isinstance(v, list) else float(v)) for k, v in d["state"].items()}
        hw = None if d.get("hand_written") is None else torch.tensor(d["hand_written"], dtype=torch.float64)
        steps[name] = StepRollouts(state, torch.tensor(d["success"], dtype=torch.bool), hw, d.get("rollouts", []))
    header = {k: v for k, v in data.items() if k not in ("steps", "format")}
    return header, steps

"""Fine-tuning the actuator around a step's prior (RoboSeek trains the actuator on keypoints
drawn uniformly around the step's prior mean mu0).

A short DAgger run on the kinematic twin (:mod:`roboseek_ms.rl.imitation`), starting from the
given (default: packaged) actuator, with Reach keypoints uniform over a box of half-side
``max(2 * prior_noise, 2 cm)`` around mu0 and a 0.15 rad cone about mu0's orientation. The twin
starts from the rest pose, not from where the step starts in the task: the fine-tuned actuator is
then used (by the ``auto`` reacher) for waypoints inside that box.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from roboseek_ms.policy.checkpoint import load_actuator, packaged_checkpoint
from roboseek_ms.rl.imitation import ImitationConfig, held_out_success, pretrain_from_ik
from roboseek_ms.rl.twin import KinematicReachEnv
from roboseek_ms.tasks.attention import AttentionSpace
from roboseek_ms.utils.io import save_atomic


def finetune_actuator(robot: str, space: AttentionSpace, steps: int, checkpoint: Path | None = None,
                      seed: int = 0, num_envs: int = 128, out: Path | None = None, progress: bool = True) -> dict:
    """DAgger on the twin over ``space`` for ``steps`` twin steps. Returns ``checkpoint`` (the
    fine-tuned weights, written atomically to ``out`` or a temporary file), ``space``, the
    held-out twin success before and after, and the wall time."""
    if steps <= 0:
        raise ValueError(f"fine-tuning needs steps > 0, got {steps}")
    src = Path(checkpoint) if checkpoint is not None else packaged_checkpoint(robot)
    policy, meta = load_actuator(src)
    t0 = time.time()
    before = held_out_success(policy, robot, space, n=64)
    twin = KinematicReachEnv(robot, num_envs, attention_space=space, seed=seed)
    icfg = ImitationConfig(steps=steps, rollout_steps=16, batch_size=512, updates_per_rollout=4, lr=2e-4,
                           expert_mix_until=0.2)
    hist = pretrain_from_ik(policy, twin, icfg, progress=progress, generator=torch.Generator().manual_seed(seed),
                            evaluate=False)
    after = held_out_success(policy, robot, space, n=64)
    out = Path(out) if out is not None else Path(tempfile.mkdtemp(prefix="roboseek-finetune-")) / f"actuator_{robot}.pt"
    save_atomic({"format": "roboseek-actuator/1", "actuator_config": meta["actuator_config"],
                 "policy": policy.state_dict(), "robot": robot, "finetuned_from": str(src),
                 "finetune_space": {"center_pos": list(space.center_pos), "center_quat": list(space.center_quat),
                                    "half_extents": list(space.half_extents)}, "global_step": steps}, out)
    return {"checkpoint": out, "space": space, "twin_success_before": before, "twin_success_after": after,
            "twin_steps": steps, "iterations": len(hist), "wall_time_s": time.time() - t0}


def prior_space(pos, quat, prior_noise: float) -> AttentionSpace:
    """The uniform space around a prior mean (module docstring)."""
    half = max(2.0 * float(prior_noise), 0.02)
    q = np.asarray(quat, dtype=float)
    return AttentionSpace(center_pos=tuple(map(float, pos)), center_quat=tuple(map(float, q / np.linalg.norm(q))),
                          half_extents=(half, half, half), cone_half_angle=0.15, twist_half_range=0.15)

"""Packaging a trained actuator into the package, with its model card."""

from __future__ import annotations

import json
import os
import platform
from dataclasses import dataclass
from pathlib import Path

import torch

from roboseek_ms.policy.checkpoint import PACKAGED_DIR, load_actuator
from roboseek_ms.utils.io import save_atomic


@dataclass(frozen=True)
class PackageActuator:
    """Copy a checkpoint's weights into roboseek_ms/checkpoints with a model card."""

    robot: str
    checkpoint: Path
    eval_report: Path
    """An eval-actuator report of this checkpoint in ManiSkill physics."""
    train_report: Path | None = None
    command: str = ""
    """The training command, as run."""
    notes: str = ""


def package_actuator(cfg: PackageActuator, dest_dir: Path = PACKAGED_DIR) -> Path:
    policy, meta = load_actuator(cfg.checkpoint)  # validates the file
    ev = json.loads(Path(cfg.eval_report).read_text())
    if ev.get("world") != "maniskill":
        raise ValueError(f"{cfg.eval_report}: field 'world' is {ev.get('world')!r}; packaged actuators are judged in ManiSkill physics")
    if Path(ev["checkpoint"]).resolve() != Path(cfg.checkpoint).resolve():
        raise ValueError(f"{cfg.eval_report}: field 'checkpoint' is {ev['checkpoint']}, not {cfg.checkpoint}")
    tr = json.loads(Path(cfg.train_report).read_text()) if cfg.train_report else {}
    dest_dir.mkdir(parents=True, exist_ok=True)
    slim = {
        "format": "roboseek-actuator/1",
        "actuator_config": meta["actuator_config"],
        "policy": policy.state_dict(),
        "git_revision": meta.get("git_revision"),
        "global_step": meta.get("global_step"),
        "robot": cfg.robot,
        "attention_spaces": meta.get("attention_spaces"),
        "evaluation": {k: ev[k] for k in ("success_rate", "position_error_median_m", "position_error_p90_m",
                                          "orientation_error_median_rad", "episodes", "seed")},
    }
    path = dest_dir / f"actuator_{cfg.robot}.pt"
    save_atomic(slim, path)
    pre = (tr.get("pretrain") or {})
    steps = ev.get("config", {}).get("max_episode_steps", 100)
    if ev.get("config", {}).get("stop_at_success", True):  # reports before reach-and-hold judging
        judged = "an episode ends at success, so errors are measured where it stopped"
        reached = ""
    else:
        judged = "every episode runs its full length and is judged at its last step (reach and hold)"
        reached = f" (within tolerance at some step: {100 * ev['reached_rate']:.1f} %)"
    card = f"""# Packaged actuator: {cfg.robot}

Transformer actor-critic (`roboseek_ms.policy.ActorCritic`), config:
`{json.dumps(meta['actuator_config'])}`

## Training
- command: `{cfg.command or '(not recorded)'}`
- seed: {tr.get('config', {}).get('seed', 'n/a')}
- DAgger pre-training on the kinematic twin in this command: {pre.get('iterations', 0)} iterations,
  {tr.get('config', {}).get('pretrain_steps', 0)} twin steps, {pre.get('wall_time_s', 0):.0f} s
- training in ManiSkill physics ({tr.get('config', {}).get('finetune_method', 'ppo')}, {tr.get('backend', 'n/a')},
  {tr.get('num_envs', 'n/a')} envs): {tr.get('global_step', 'n/a')} steps, {tr.get('wall_time_s', 0):.0f} s
- git revision: {meta.get('git_revision')}
- machine: {os.cpu_count()} CPU cores, {platform.machine()}, no GPU, torch {torch.__version__}

## Evaluation (ManiSkill physics, `roboseek eval-actuator`)
- {ev['episodes']} held-out keypoints (seed {ev['seed']}), deterministic actions, {steps} steps at
  20 Hz; {judged}
- success (TCP within 1 cm and 0.1 rad): {100 * ev['success_rate']:.1f} %{reached}
- position error: median {1000 * ev['position_error_median_m']:.1f} mm, 90th percentile {1000 * ev['position_error_p90_m']:.1f} mm
- orientation error: median {ev['orientation_error_median_rad']:.3f} rad

{cfg.notes}
"""
    save_atomic(lambda tmp: Path(tmp).write_text(card), dest_dir / f"actuator_{cfg.robot}.md")
    return path

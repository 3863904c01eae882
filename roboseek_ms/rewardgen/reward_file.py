"""The reward file: generated task-completion rewards that ``roboseek cem``, ``roboseek pipeline``
and the task env's dense reward use in place of the hand-written ones (``--rewards FILE``)::

    {"format": "roboseek-rewards/1", "env": "RoboSeek-DrawerPlacing-v1", "model": "...",
     "steps": {step: {"code": "...", "code_sha256", "prompt_sha256", "model", "from_cache",
                      "validation": {"auc", "auc_threshold", "rollouts", ..., "validation_s"}}},
     "refused": {step: {"rule", "line", "message", "prompt_sha256", "code"}}}

Steps the file does not hold keep their hand-written rewards. Loading checks the code again (the
AST allow-list, and that it is the code that was validated: its hash) and defines it with the
restricted namespace (:func:`~roboseek_ms.rewardgen.runtime.compile_reward`).
"""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path

from roboseek_ms.rewardgen.rules import check_program
from roboseek_ms.rewardgen.runtime import StateReward, compile_reward
from roboseek_ms.utils.io import read_json, save_atomic

FORMAT = "roboseek-rewards/1"


def code_hash(code: str) -> str:
    return hashlib.sha256(code.encode()).hexdigest()


def write_reward_file(path: Path, header: dict, steps: dict, refused: dict) -> Path:
    save_atomic({"format": FORMAT, **header, "steps": steps, "refused": refused}, Path(path))
    return Path(path)


def read_reward_file(path: Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"--rewards {path}: no such file")
    data = read_json(path, fmt=FORMAT)
    for name, entry in data.get("steps", {}).items():
        if not isinstance(entry, dict) or not isinstance(entry.get("code"), str):
            raise ValueError(f"{path}: steps.{name}: want an object with a 'code' string")
    return data


def load_rewards(path: Path, env) -> dict[str, StateReward]:
    """The file's rewards for ``env``'s task, checked again (module docstring)."""
    u = getattr(env, "unwrapped", env)
    data = read_reward_file(path)
    env_id = u.spec.id if getattr(u, "spec", None) is not None else None
    if env_id is not None and data.get("env") != env_id:
        raise ValueError(f"{path}: field 'env' is {data.get('env')!r}, the task is {env_id!r}")
    quantities = u.REWARD_STATE
    out = {}
    for name, entry in data["steps"].items():
        u.step_by_name(name)  # KeyError with the valid names
        code = entry["code"]
        if entry.get("code_sha256") != code_hash(code):
            raise ValueError(f"{path}: steps.{name}: the code is not the code that was validated (its sha256 differs "
                             "from 'code_sha256'); run roboseek reward-gen again")
        check_program(code, quantities, where=f"{path}: steps.{name}")
        prov = {k: entry.get(k) for k in ("model", "prompt_sha256", "code_sha256", "validation")}
        out[name] = StateReward(compile_reward(code), quantities, code, prov)
    return out


def install_rewards(env, rewards: dict[str, StateReward]) -> None:
    """``env``'s steps take ``rewards`` (by step name) as their task-completion rewards."""
    u = getattr(env, "unwrapped", env)
    u.task_steps = tuple(dataclasses.replace(s, reward=rewards[s.name]) if s.name in rewards else s
                         for s in u.task_steps)


def provenance(path: Path, rewards: dict[str, StateReward]) -> dict:
    """What a report says about the rewards it used."""
    data = Path(path).read_bytes()
    return {"file": str(path), "file_sha256": hashlib.sha256(data).hexdigest(),
            "steps": {k: r.provenance for k, r in rewards.items()}}


def use_reward_file(env, path: Path | None) -> dict:
    """Install ``path``'s rewards in ``env`` (None: the hand-written ones stay); the provenance for
    reports (``{"source": "hand-written"}`` without a file)."""
    if path is None:
        return {"source": "hand-written"}
    rewards = load_rewards(path, env)  # RewardRejected is a ValueError naming the file, step, rule and line
    install_rewards(env, rewards)
    return {"source": "generated", **provenance(path, rewards)}

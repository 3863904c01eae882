"""The task registry: env ids from gymnasium's registry, checked ids and robot uids, one env
factory, and the package folders a task's sim world is built from."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym

from roboseek_ms.agents import ROBOT_UIDS


def env_ids() -> list[str]:
    """Every RoboSeek env id registered with gymnasium."""
    import roboseek_ms  # noqa: F401  (registration)

    return sorted(k for k in gym.registry if k.startswith("RoboSeek-"))


def task_ids() -> list[str]:
    """The long-horizon task ids (those with steps), Reach excluded."""
    return [i for i in env_ids() if i != "RoboSeek-Reach-v1"]


def check_env_id(env_id: str) -> str:
    import roboseek_ms  # noqa: F401

    bare = env_id.split(":", 1)[1] if env_id.startswith("roboseek_ms:") else env_id
    if bare not in gym.registry:
        raise ValueError(f"unknown env id {env_id!r}; valid: {env_ids()}")
    return bare


def check_robot_uid(uid: str) -> str:
    if uid not in ROBOT_UIDS:
        raise ValueError(f"unknown robot uid {uid!r}; valid: {list(ROBOT_UIDS)}")
    return uid


def task_class(env_id: str):
    """The env class behind ``env_id``."""
    from mani_skill.utils.registration import REGISTERED_ENVS

    return REGISTERED_ENVS[check_env_id(env_id)].cls


def make_env(env_id: str, robot: str, control_mode: str = "pd_joint_delta_pos", **kwargs):
    """gym.make with clear errors for unknown ids, uids and controllers."""
    bare = check_env_id(env_id)
    check_robot_uid(robot)
    from mani_skill.agents.registration import REGISTERED_AGENTS

    agent_cls = REGISTERED_AGENTS[robot].agent_cls
    try:
        env = gym.make(bare, robot_uids=robot, control_mode=control_mode, **kwargs)
    except AssertionError as e:
        if "not in supported modes" in str(e) or control_mode not in str(e):
            modes = sorted(agent_cls._controller_configs.fget(agent_cls.__new__(agent_cls)).keys())
            raise ValueError(f"unknown controller {control_mode!r} for {robot}; valid: {modes}") from e
        raise
    return env


def package_dirs(env_id: str, root: Path) -> dict[str, Path]:
    """``root/<object>`` for the task's objects (its ``SPEC.objects``)."""
    objects = task_class(env_id).SPEC.objects
    root = Path(root)
    missing = [c for c in objects if not (root / c / "asset.json").exists()]
    if missing:
        raise FileNotFoundError(f"{root}: no package for {missing} (want {[str(root / c) for c in objects]})")
    return {c: root / c for c in objects}


def make_task_env(env_id: str, robot: str, world: str = "sim", packages_dir: Path | None = None,
                  render: bool = False, **kw):
    """The task env on the CPU simulator; the sim world from the packages in ``packages_dir``."""
    extra = dict(kw)
    if packages_dir is not None:
        extra["packages"] = package_dirs(env_id, packages_dir)
    if render:
        extra["render_mode"] = "rgb_array"
    return make_env(env_id, robot, obs_mode="state_dict", sim_backend="physx_cpu", world=world, **extra)

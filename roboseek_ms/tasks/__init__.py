"""ManiSkill tasks of RoboSeek (registered on import)."""

from roboseek_ms.tasks.reach import ReachEnv

ENV_IDS = ("RoboSeek-Reach-v1",)

__all__ = ["ReachEnv", "ENV_IDS"]

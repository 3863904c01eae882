"""ManiSkill tasks of RoboSeek (registered on import)."""

from roboseek_ms.tasks.drawer_placing import DrawerPlacingEnv
from roboseek_ms.tasks.reach import ReachEnv

ENV_IDS = ("RoboSeek-Reach-v1", "RoboSeek-DrawerPlacing-v1")

__all__ = ["ReachEnv", "DrawerPlacingEnv", "ENV_IDS"]

"""The project's robots as ManiSkill agents (registered on import)."""

from roboseek_ms.agents.kinova_gen3 import KinovaGen3
from roboseek_ms.agents.piper import Piper

ROBOT_UIDS = (KinovaGen3.uid, Piper.uid)

__all__ = ["KinovaGen3", "Piper", "ROBOT_UIDS"]

"""The project's robots as ManiSkill agents (registered on import)."""

from roboseek_ms.agents.kinova_gen3 import KinovaGen3
from roboseek_ms.agents.piper import Piper

ROBOT_UIDS = (KinovaGen3.uid, Piper.uid)
_AGENTS = {KinovaGen3.uid: KinovaGen3, Piper.uid: Piper}


def agent_class(uid: str):
    """The agent class of robot ``uid`` (its keyframes, gains and limits as class constants)."""
    if uid not in _AGENTS:
        raise KeyError(f"unknown robot uid {uid!r}; valid: {list(ROBOT_UIDS)}")
    return _AGENTS[uid]


__all__ = ["KinovaGen3", "Piper", "ROBOT_UIDS", "agent_class"]

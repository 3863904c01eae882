"""Tasks of the AgileX Piper (registered on import)."""

from roboseek_ms.tasks.piper.drawer_pick_out import DrawerPickOutEnv
from roboseek_ms.tasks.piper.microwave_placing import MicrowavePlacingEnv

__all__ = ["DrawerPickOutEnv", "MicrowavePlacingEnv"]

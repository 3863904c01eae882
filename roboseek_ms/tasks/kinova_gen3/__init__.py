"""Tasks of the Kinova Gen3 (registered on import)."""

from roboseek_ms.tasks.kinova_gen3.drawer_placing import DrawerPlacingEnv

__all__ = ["DrawerPlacingEnv"]

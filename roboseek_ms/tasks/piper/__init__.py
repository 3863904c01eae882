"""Tasks of the AgileX Piper (registered on import)."""

from roboseek_ms.tasks.piper.drawer_pick_out import DrawerPickOutEnv

__all__ = ["DrawerPickOutEnv"]

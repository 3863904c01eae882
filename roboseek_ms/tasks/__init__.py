"""ManiSkill tasks of RoboSeek (registered on import): Reach, and one module per long-horizon task
under ``kinova_gen3/`` and ``piper/`` on the task base (:mod:`roboseek_ms.tasks.base`)."""

from roboseek_ms.tasks import kinova_gen3, piper  # noqa: F401
from roboseek_ms.tasks.kinova_gen3.drawer_placing import DrawerPlacingEnv
from roboseek_ms.tasks.piper.drawer_pick_out import DrawerPickOutEnv
from roboseek_ms.tasks.piper.microwave_placing import MicrowavePlacingEnv
from roboseek_ms.tasks.reach import ReachEnv

__all__ = ["ReachEnv", "DrawerPlacingEnv", "DrawerPickOutEnv", "MicrowavePlacingEnv"]

"""RoboSeek as a ManiSkill3 plugin.

Importing the package registers its agents (``kinova_gen3``, ``piper``) and tasks
(``RoboSeek-*-v1``) with ManiSkill and gymnasium, so ``gym.make("roboseek_ms:RoboSeek-Reach-v1")``
works from any tool that accepts gymnasium's ``module:id`` form.
"""

__version__ = "0.1.0"

from roboseek_ms import (  # noqa: E402,F401
    _no_prompt,  # noqa: E402,F401  (before anything can trigger a download)
    agents,
    tasks,
)

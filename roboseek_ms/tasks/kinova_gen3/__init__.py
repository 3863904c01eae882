"""Tasks of the Kinova Gen3 (registered on import)."""

from roboseek_ms.tasks.kinova_gen3.barbecue import BarbecueEnv
from roboseek_ms.tasks.kinova_gen3.drawer_placing import DrawerPlacingEnv
from roboseek_ms.tasks.kinova_gen3.oven_placing import OvenPlacingEnv
from roboseek_ms.tasks.kinova_gen3.pour_food import PourFoodEnv
from roboseek_ms.tasks.kinova_gen3.pour_milk import PourMilkEnv
from roboseek_ms.tasks.kinova_gen3.scoop_cereal import ScoopCerealEnv

__all__ = ["BarbecueEnv", "DrawerPlacingEnv", "OvenPlacingEnv", "PourFoodEnv", "PourMilkEnv", "ScoopCerealEnv"]

"""The embodied actuator: a transformer actor-critic over keypoint and joint tokens (and an MLP)."""

from roboseek_ms.policy.actor_critic import ActorCritic, ActuatorConfig, actuator_inputs

__all__ = ["ActorCritic", "ActuatorConfig", "actuator_inputs"]

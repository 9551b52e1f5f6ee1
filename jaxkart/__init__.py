"""jaxkart: a JAX/Flax Decision Transformer that drives SuperTuxKart from what the kart sees."""

from jaxkart.env import ENV_ID, FLAT_ENV_ID, register

register()  # gymnasium.make("jaxkart/SuperTuxKart-v0", ...) works once jaxkart is imported

__all__ = ["ENV_ID", "FLAT_ENV_ID"]

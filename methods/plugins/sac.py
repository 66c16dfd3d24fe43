"""``sac``: plain SAC from scratch, no base policy (the engine's core, and a lower reference)."""

from methods.method import Method, register_method


@register_method
class SAC(Method):
    name = "sac"
    description = "SAC from scratch on the sparse reward (no base policy)"

# penalised_decorator.py (the README's "Adding a method" example; tests keep the two equal)
from dataclasses import dataclass

import torch

from methods.method import register_method
from methods.plugins.policy_decorator import DecoratorConfig, PolicyDecorator


@dataclass
class PenalisedConfig(DecoratorConfig):
    """Args:
    penalty: weight of the mean squared deterministic residual in the actor loss.
    """

    penalty: float = 1.0

    def __post_init__(self):
        super().__post_init__()
        if self.penalty < 0:
            raise ValueError(f"penalty must be >= 0, got {self.penalty}")


@register_method
class PenalisedDecorator(PolicyDecorator):
    name = "penalised_decorator"
    description = "Policy Decorator with an L2 penalty on the residual's mean"
    Config = PenalisedConfig
    ablations = {"penalty": [(f"penalty={p}", (f"method.penalty={p}",)) for p in (0.1, 1.0, 10.0)]}

    def actor_loss(self, agent, batch, default, log_prob):
        x = self.actor_input(batch["obs"], batch, next_state=False)
        mean = torch.tanh(agent.actor.mean(agent.actor.trunk(x)))
        return default + self.cfg.penalty * mean.pow(2).mean()

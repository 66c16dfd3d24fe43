# smooth_decorator.py (the README's "Adding a method" example; tests keep the two equal)
from dataclasses import dataclass

from methods.method import register_method
from methods.plugins.policy_decorator import DecoratorConfig, PolicyDecorator


@dataclass
class SmoothConfig(DecoratorConfig):
    """Args:
    smoothness: weight of the squared change of the deterministic residual from s to s'.
    """

    smoothness: float = 1.0

    def __post_init__(self):
        super().__post_init__()
        if self.smoothness < 0:
            raise ValueError(f"smoothness must be >= 0, got {self.smoothness}")


@register_method
class SmoothDecorator(PolicyDecorator):
    name = "smooth_decorator"
    description = "Policy Decorator with a temporal smoothness penalty on the residual (CAPS, Mysore et al. 2021)"
    Config = SmoothConfig
    ablations = {"smoothness": [(f"smoothness={w}", (f"method.smoothness={w}",)) for w in (0.1, 1.0, 10.0)]}

    def actor_loss(self, agent, batch, default, log_prob):
        now = agent.actor(self.actor_input(batch["obs"], batch, next_state=False), deterministic=True)[0]
        later = agent.actor(self.actor_input(batch["next_obs"], batch, next_state=True), deterministic=True)[0]
        loss = super().actor_loss(agent, batch, default, log_prob)  # keeps method.mean_penalty working
        return loss + self.cfg.smoothness * (now - later).pow(2).mean()

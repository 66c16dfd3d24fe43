"""``ppo_finetune``: the base network as PPO's actor, fine-tuned online (the paper's RL fine-tuning
baseline with the PPO backbone, ``appendix:ppo``; ``--set backbone=ppo``).

The actor is ``sac_finetune``'s (``methods.finetune.BaseActor``: LoRA where the paper puts it, a
state-independent log-std, starting exactly at the base on the modified base); the core is
``methods.ppo`` with its value network on the observation.
"""

from __future__ import annotations

from methods.finetune import BaseActorMethod
from methods.method import register_method
from methods.plugins.sac_finetune import SACFinetuneOptions


@register_method
class PPOFinetune(BaseActorMethod):
    name = "ppo_finetune"
    description = "the base network itself as PPO's actor (LoRA adapters), fine-tuned online"
    Config = SACFinetuneOptions
    backbones = ("ppo",)

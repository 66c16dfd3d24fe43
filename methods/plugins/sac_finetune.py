"""``sac_finetune``: the base policy itself as SAC's actor, fine-tuned online (the paper's "RL
fine-tuning" baseline, ``appendix:sac_bet``; methods_spec section 5).

The actor is ``methods.finetune.BaseActor``: the base network with LoRA adapters where the paper
puts them (BeT: all attention layers and the regression head's offsets) and a learned
state-independent log-std, starting exactly at the base (the paper's modified base, ``bench
train-base --set model.tanh_head=True --set model.action_scale=0.5``, or a plain one; a base
acting with dropout is refused: ``--set base_rollout=eval``). The critic is the
engine's MLP (``appendix:Q-architecture``) on the raw observation and the actor's action. No
critic warm-up: the paper tried one, saw the entropy coefficient and the critic loss explode, and
chose none (``appendix:warmstart``); ``--set sac.critic_warmup=N`` adds it. Bases that act in
chunks (Diffusion Policy) are refused: DIPO fine-tunes them.
"""

from __future__ import annotations

from dataclasses import dataclass

from methods.finetune import BaseActorMethod, FinetuneOptions
from methods.method import register_method


@dataclass
class SACFinetuneOptions(FinetuneOptions):
    __doc__ = FinetuneOptions.__doc__

    def __post_init__(self):
        super().__post_init__()
        if self.actor != "base":
            raise ValueError("sac_finetune fine-tunes the base: actor must be base (plain SAC is the `sac` method)")


@register_method
class SACFinetune(BaseActorMethod):
    name = "sac_finetune"
    description = "the base network itself as SAC's actor (LoRA adapters), fine-tuned online"
    Config = SACFinetuneOptions

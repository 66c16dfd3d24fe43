"""``rlpd``: RLPD (Ball et al. 2023), SAC whose every update batch is half demonstrations.

As the Policy Decorator paper runs it (``appendix:baselines``: "the other experiment setup
follows" SAC fine-tuning of BeT; methods_spec section 7): the actor is the pre-trained base
fine-tuned through LoRA (``methods.finetune``, as ``sac_finetune``), with symmetric sampling
(each batch ``offline_ratio`` demo transitions, the rest online), LayerNorm critics, the shared
engine's twin critics and update ratio instead of RLPD's ensemble of 10 at UTD 20
(``sac.num_critics``, ``sac.target_subset``, ``sac.actor_q``, ``sac.utd`` give the original) and
no entropy term in the TD target, RLPD's setting for sparse rewards. ``method.actor=fresh`` is
the original RLPD's new Gaussian actor on the raw observation. The demos are the ones the
task's base is trained on, relabelled with the online sparse reward (``methods.offline``).
"""

from __future__ import annotations

from dataclasses import dataclass

from methods.finetune import BaseActorMethod, FinetuneOptions
from methods.method import register_method
from methods.offline import OfflineMethod, OfflineOptions


@dataclass
class RLPDOptions(FinetuneOptions, OfflineOptions):
    """Args:
    offline_ratio: share of each update batch drawn from the demonstrations (RLPD: 0.5).
    actor, lora_rank, lora_alpha, init_log_std: the fine-tuned base actor (``methods.finetune``).
    """

    def __post_init__(self):
        FinetuneOptions.__post_init__(self)
        OfflineOptions.__post_init__(self)


@register_method
class RLPD(BaseActorMethod, OfflineMethod):
    name = "rlpd"
    description = "RLPD: the base fine-tuned with SAC, half of every batch from the demonstrations"
    Config = RLPDOptions
    run_defaults = ("sac.critic_layer_norm=True", "sac.entropy_backup=False")

    def resolved(self) -> dict:
        return {**super().resolved(), "offline_ratio": self.cfg.offline_ratio, "demos": self.demo_summary}

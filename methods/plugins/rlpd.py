"""``rlpd``: RLPD (Ball et al. 2023), SAC from scratch whose every update batch is half demonstrations.

As the Policy Decorator paper runs it (methods_spec section 7): no base policy, a fresh Gaussian
actor; symmetric sampling (each batch ``offline_ratio`` demo transitions, the rest online);
LayerNorm critics; the shared engine's twin critics and update ratio instead of RLPD's ensemble
of 10 at UTD 20 (``sac.num_critics``, ``sac.target_subset``, ``sac.actor_q``, ``sac.utd`` give
the original); no entropy term in the TD target, RLPD's setting for sparse rewards. The demos
are the ones the task's base is trained on, relabelled with the online sparse reward
(``methods.offline``).
"""

from __future__ import annotations

from dataclasses import dataclass

from methods.method import register_method
from methods.offline import OfflineMethod, OfflineOptions


@dataclass
class RLPDOptions(OfflineOptions):
    """Args:
    offline_ratio: share of each update batch drawn from the demonstrations (RLPD: 0.5).
    """


@register_method
class RLPD(OfflineMethod):
    name = "rlpd"
    description = "RLPD: SAC from scratch, half of every batch from the demonstrations"
    Config = RLPDOptions
    run_defaults = ("sac.critic_layer_norm=True", "sac.entropy_backup=False")

    def resolved(self) -> dict:
        return {"offline_ratio": self.cfg.offline_ratio, "demos": self.demo_summary}

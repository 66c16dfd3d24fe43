"""``calql``: Cal-QL (Nakamoto et al. 2023): offline pretraining on the demos with a calibrated
conservative critic, then online SAC.

As the Policy Decorator paper runs it (``appendix:baselines``, ``fig:cal_ql`` curve E;
methods_spec section 9): the actor is the pre-trained base "with gradients open" (LoRA,
``methods.finetune``); ``pretrain_updates`` updates on demo batches alone before the first env
step (so the step-0 evaluation is the pretrained policy), each with CQL's max backup over
``backup_samples`` actions at s' and no entropy term, and CQL's term added to the critic loss,

    alpha * mean(logsumexp[Q(s, a_rand) - log 0.5^|A|,  max(Q(s, a ~ pi(s')), G) - log pi,
                           max(Q(s, a ~ pi(s)), G) - log pi] - Q(s, a_data))

with ``cql_samples`` actions in each set and ``G`` the demo step's Monte-Carlo return to go (the
calibration: the policy's values are not pushed below what the data achieved); then plain
online SAC (the paper's choice, which avoids Cal-QL's online critic cost) with that actor and
the offline-trained critic, each batch ``offline_ratio`` demos (Cal-QL's mixing); ``--set
sac.target_samples=10 --set sac.entropy_backup=False`` keeps the max backup online (the earlier
variant); ``method.actor=fresh`` is a new MLP actor (``fig:cal_ql`` curve C). Cal-QL's Adroit reward
scale (x10 + 5) and wider networks are not applied: every method here shares the {-1, 0} reward
and the 3x256 networks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from methods.finetune import BaseActorMethod, FinetuneOptions
from methods.method import register_method
from methods.offline import OfflineMethod, OfflineOptions


@dataclass
class CalQLOptions(FinetuneOptions, OfflineOptions):
    """Args:
    pretrain_updates: offline updates before the first env step (Cal-QL on Adroit: 20 x 1000).
    cql_alpha: weight of the conservative term (Cal-QL on Adroit: 1).
    cql_samples: actions per state in each of the term's three sets (random, pi(s), pi(s')).
    backup_samples: actions at s' the offline TD target maxes over (CQL's max backup: 10).
    calibrated: clamp the policy's values in the term from below by the return to go (Cal-QL);
        off: plain CQL.
    offline_ratio: share of each online update batch drawn from the demos (Cal-QL: 0.5).
    actor, lora_rank, lora_alpha, init_log_std: the fine-tuned base actor (``methods.finetune``).
    """

    pretrain_updates: int = 20_000
    cql_alpha: float = 1.0
    cql_samples: int = 10
    backup_samples: int = 10
    calibrated: bool = True

    def __post_init__(self):
        FinetuneOptions.__post_init__(self)
        OfflineOptions.__post_init__(self)
        if self.pretrain_updates < 1 or self.cql_samples < 1 or self.backup_samples < 1:
            raise ValueError("pretrain_updates, cql_samples and backup_samples must be >= 1")
        if self.cql_alpha < 0:
            raise ValueError(f"cql_alpha must be >= 0, got {self.cql_alpha}")


@register_method
class CalQL(BaseActorMethod, OfflineMethod):
    name = "calql"
    description = "Cal-QL: calibrated conservative offline pretraining of the base actor, then online SAC"
    Config = CalQLOptions

    @property
    def pretrain_updates(self) -> int:
        return self.cfg.pretrain_updates

    def pretrain_update(self, agent, batch, generator):
        return agent.update(batch, self, generator, target_samples=self.cfg.backup_samples, entropy_backup=False)

    def critic_loss_extra(self, agent, batch, generator):
        if "mc_return" not in batch:  # online batches: plain SAC
            return 0.0
        obs, n = batch["obs"], self.cfg.cql_samples
        size, width = len(obs), self.actor_out_dim
        rep = {key: value.repeat_interleave(n, 0) for key, value in batch.items()}
        with torch.no_grad():
            a_here, logp_here = agent.actor(self.actor_input(rep["obs"], rep, next_state=False), generator)
            a_there, logp_there = agent.actor(self.actor_input(rep["next_obs"], rep, next_state=True), generator)
        a_rand = torch.rand(size * n, width, generator=generator, device=obs.device) * 2 - 1
        here = rep["obs"]
        # one critic pass for the three sets, all at s (pi(s')'s actions too, as CQL)
        q_rand, q_there, q_here = agent.q(here.repeat(3, 1), torch.cat([a_rand, a_there, a_here])).chunk(3, -1)
        if self.cfg.calibrated:
            bound = batch["mc_return"].repeat_interleave(n)
            q_here, q_there = torch.maximum(q_here, bound), torch.maximum(q_there, bound)
        sets = torch.stack([q_rand - width * math.log(0.5), q_there - logp_there, q_here - logp_here], -1)
        sets = sets.view(len(sets), size, n * 3)  # (E, state, its 3n values): rows b*n .. b*n + n-1 are b's
        q_data = agent.q(obs, batch["actor_out"])
        return self.cfg.cql_alpha * (torch.logsumexp(sets, -1) - q_data).mean(1).sum()

    def resolved(self) -> dict:
        return {**super().resolved(), "pretrain_updates": self.cfg.pretrain_updates,
                "offline_ratio": self.cfg.offline_ratio, "demos": self.demo_summary}

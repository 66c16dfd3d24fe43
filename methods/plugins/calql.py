"""``calql``: Cal-QL (Nakamoto et al. 2023): offline pretraining on the demos with a calibrated
conservative critic, then online SAC on half-demo batches.

As the Policy Decorator paper runs it (methods_spec section 9): no base policy; ``pretrain_updates``
updates on demo batches alone before the first env step (so the step-0 evaluation is the
pretrained policy), each adding CQL's term to the critic loss,

    alpha * mean(logsumexp[Q(s, a_rand) - log 0.5^|A|,  max(Q(s, a ~ pi(s')), G) - log pi,
                           max(Q(s, a ~ pi(s)), G) - log pi] - Q(s, a_data))

with ``cql_samples`` actions in each set and ``G`` the demo step's Monte-Carlo return to go (the
calibration: the policy's values are not pushed below what the data achieved); then online SAC
without the term, each batch ``offline_ratio`` demos. The TD target is CQL's max backup over 10
actions at s' without an entropy term, in both phases (``run_defaults``). Exploration starts
from the pretrained actor, not uniform noise. Cal-QL's Adroit reward scale (x10 + 5) and wider
networks are not applied: every method here shares the {-1, 0} reward and the 3x256 networks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from methods.method import register_method
from methods.offline import OfflineMethod, OfflineOptions


@dataclass
class CalQLOptions(OfflineOptions):
    """Args:
    pretrain_updates: offline updates before the first env step (Cal-QL on Adroit: 20 x 1000).
    cql_alpha: weight of the conservative term (Cal-QL on Adroit: 1).
    cql_samples: actions per state in each of the term's three sets (random, pi(s), pi(s')).
    calibrated: clamp the policy's values in the term from below by the return to go (Cal-QL);
        off: plain CQL.
    offline_ratio: share of each online update batch drawn from the demos (Cal-QL: 0.5).
    """

    pretrain_updates: int = 20_000
    cql_alpha: float = 1.0
    cql_samples: int = 10
    calibrated: bool = True

    def __post_init__(self):
        super().__post_init__()
        if self.pretrain_updates < 1 or self.cql_samples < 1:
            raise ValueError("pretrain_updates and cql_samples must be >= 1")
        if self.cql_alpha < 0:
            raise ValueError(f"cql_alpha must be >= 0, got {self.cql_alpha}")


@register_method
class CalQL(OfflineMethod):
    name = "calql"
    description = "Cal-QL: calibrated conservative offline pretraining on the demos, then online SAC"
    Config = CalQLOptions
    run_defaults = ("sac.target_samples=10", "sac.entropy_backup=False")
    random_warmup = False  # explore from the pretrained actor

    @property
    def pretrain_updates(self) -> int:
        return self.cfg.pretrain_updates

    def critic_loss_extra(self, agent, batch, generator):
        if "mc_return" not in batch:  # online batches: plain SAC
            return 0.0
        obs, n = batch["obs"], self.cfg.cql_samples
        size, width = len(obs), self.actor_out_dim
        here, there = obs.repeat_interleave(n, 0), batch["next_obs"].repeat_interleave(n, 0)
        with torch.no_grad():
            a_here, logp_here = agent.actor(here, generator)
            a_there, logp_there = agent.actor(there, generator)
        a_rand = torch.rand(size * n, width, generator=generator) * 2 - 1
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
        return {"pretrain_updates": self.cfg.pretrain_updates, "offline_ratio": self.cfg.offline_ratio,
                "demos": self.demo_summary}

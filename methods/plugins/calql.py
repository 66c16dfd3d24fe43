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
calibration: the policy's values are not pushed below what the data achieved); then online
SAC (the paper's choice, which avoids Cal-QL's online critic cost; no entropy backup, as the
official code) with that actor and
the offline-trained critic, each batch ``offline_ratio`` demos (Cal-QL's mixing); ``--set
sac.target_samples=10`` keeps the max backup online (the earlier variant); ``method.actor=fresh``
is a new MLP actor (``fig:cal_ql`` curve C).

As the official code (nakamotoo/Cal-QL@ac6eafe) runs Adroit (``scripts/run_adroit.sh``): the
critic learns from r' = reward_scale * r + reward_bias, r the shared {-1, 0} success reward, so
{-5, 5} (``replay_buffer.py`` and ``sampler.py`` scale first, then add the bias), on the demos and
the online replay alike (``reward_transform``), and ``G`` is the discounted return of r' (a
failed demo's r' / (1 - gamma)); reported success stays the env's. Its entropy coefficient is
auto-tuned in both phases (target -|A|) and is one coefficient with one Adam state across the
handoff (``conservative_sac_main.py`` keeps one agent), as bench's one agent; no phase backs it up
into the TD target (``backup_entropy=False``), hence ``run_defaults``: with SAC's backup online
the handed-over coefficient times the base actor's large log pi (20-90) drove Q far below what
the reward allows. It starts at 1.0 there and in the paper profile; the quick profile starts
every method at 0.01. Not applied: its 512-wide networks (every method here has 3x256).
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
    reward_scale: the critic's reward is r' = reward_scale * r + reward_bias, r the shifted {-1, 0}
        success reward (Cal-QL on Adroit: 10; 1 with bias 0: the reward every method shares).
    reward_bias: added after the scale (Cal-QL on Adroit: 5, so r' is -5 or 5).
    offline_ratio: share of each online update batch drawn from the demos (Cal-QL on Adroit:
        ``mixing_ratio=0.5``, int(0.5 B) of each batch; the offline phase draws demos alone).
    actor, lora_rank, lora_alpha, init_log_std: the fine-tuned base actor (``methods.finetune``).
    """

    pretrain_updates: int = 20_000
    cql_alpha: float = 1.0
    cql_samples: int = 10
    backup_samples: int = 10
    calibrated: bool = True
    reward_scale: float = 10.0
    reward_bias: float = 5.0

    def __post_init__(self):
        FinetuneOptions.__post_init__(self)
        OfflineOptions.__post_init__(self)
        if self.pretrain_updates < 1 or self.cql_samples < 1 or self.backup_samples < 1:
            raise ValueError("pretrain_updates, cql_samples and backup_samples must be >= 1")
        if self.cql_alpha < 0:
            raise ValueError(f"cql_alpha must be >= 0, got {self.cql_alpha}")
        if self.reward_scale <= 0:
            raise ValueError(f"reward_scale must be > 0, got {self.reward_scale}")


@register_method
class CalQL(BaseActorMethod, OfflineMethod):
    name = "calql"
    description = "Cal-QL: calibrated conservative offline pretraining of the base actor, then online SAC"
    Config = CalQLOptions
    run_defaults = ("sac.entropy_backup=False",)  # the official backup_entropy=False, online too

    @property
    def pretrain_updates(self) -> int:
        return self.cfg.pretrain_updates

    def reward_transform(self, reward):
        return self.cfg.reward_scale * reward + self.cfg.reward_bias

    def pretrain_update(self, agent, batch, generator):
        return agent.update(batch, self, generator, target_samples=self.cfg.backup_samples, entropy_backup=False)

    def critic_loss_extra(self, agent, batch, generator):
        if "mc_return" not in batch:  # online batches: plain SAC
            return 0.0
        q_rand, q_there, logp_there, q_here, logp_here = self.conservative_values(agent, batch, generator)
        width, size = self.actor_out_dim, len(batch["obs"])
        sets = torch.stack([q_rand - width * math.log(0.5), q_there - logp_there, q_here - logp_here], -1)
        sets = sets.view(len(sets), size, -1)  # (E, state, its 3n values): rows b*n .. b*n + n-1 are b's
        q_data = agent.q(batch["obs"], batch["actor_out"])
        return self.cfg.cql_alpha * (torch.logsumexp(sets, -1) - q_data).mean(1).sum()

    def conservative_values(self, agent, batch, generator):
        """The term's values at s, (E, B * n) each (rows b*n .. b*n + n-1 for state b): Q of the
        uniform actions; Q of pi(s')'s and of pi(s)'s actions, calibrated to max(Q, G) (Cal-QL),
        each with its log pi."""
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
        return q_rand, q_there, logp_there, q_here, logp_here

    def resolved(self) -> dict:
        return {**super().resolved(), "pretrain_updates": self.cfg.pretrain_updates,
                "offline_ratio": self.cfg.offline_ratio, "demos": self.demo_summary}

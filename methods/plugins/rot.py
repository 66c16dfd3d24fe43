"""``rot``: ROT (Haldar et al. 2022), a behaviour-cloned actor fine-tuned on optimal-transport
rewards, regularised toward its BC self where the critic prefers it.

As the Policy Decorator paper runs it (methods_spec section 8), on states: no base policy;
``bc_updates`` updates of behaviour cloning on the demos before the first env step (so the
step-0 evaluation is the BC actor), then a frozen copy of it, ``pi_BC``; DrQ-v2 updates
(``run_defaults``: fixed-std 0.1 exploration, target noise clipped at 0.3, 3-step returns, no
entropy). The env's success reward is not used: each training episode is rewarded by optimal
transport to the demos when it ends (``methods.ot_reward``). The actor loss is

    (1 - lambda) * -min Q(s, pi(s)) + bc_weight * lambda * -log N(a_demo; mu(s_demo), 0.1)

with lambda the soft Q-filter, the share of the batch's states where min Q(s, mu_BC(s)) >
min Q(s, mu(s)). ROT's image encoder, its target-trunk features and its 1024-wide networks
are not used: states, and the shared 3x256 networks.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import numpy as np
import torch

from methods.method import Method, register_method
from methods.offline import method_demos
from methods.ot_reward import OTOptions, OTRewarder
from tasks.errors import BenchError


@dataclass
class ROTOptions(OTOptions):
    """Args:
    bc_updates: behaviour-cloning updates of the actor before the first env step (ROT's BC actor).
    bc_weight: weight of the BC term in the actor loss (ROT: 0.03).
    """

    bc_updates: int = 5000
    bc_weight: float = 0.03

    def __post_init__(self):
        super().__post_init__()
        if self.bc_updates < 1 or self.bc_weight < 0:
            raise ValueError("bc_updates must be >= 1 and bc_weight >= 0")


@register_method
class ROT(Method):
    name = "rot"
    description = "ROT: a BC actor fine-tuned on optimal-transport rewards with a soft Q-filtered BC term"
    Config = ROTOptions
    run_defaults = ("sac.fixed_std=0.1", "sac.n_step=3", "sac.entropy_backup=False")
    relabels_episodes = True
    random_warmup = False  # explore from the BC actor

    def __init__(self, cfg: ROTOptions, ctx):
        super().__init__(cfg, ctx)
        dataset = method_demos(self)
        self.demo_obs = torch.from_numpy(np.concatenate([e.observations for e in dataset.episodes])).float()
        self.demo_act = torch.from_numpy(np.concatenate([e.actions for e in dataset.episodes])).float().clamp(-1, 1)
        self.rewarder = OTRewarder(dataset, cfg.sinkhorn_epsilon, cfg.sinkhorn_iters, cfg.reward_scale)
        self.num_demos = dataset.num_episodes
        self.bc_actor = None  # the frozen BC actor, copied at the first online update
        self._lambda = torch.zeros(())

    @property
    def pretrain_updates(self) -> int:
        return self.cfg.bc_updates

    def make_actor(self, sac_cfg):
        if sac_cfg.fixed_std is None:  # its BC term is the likelihood under that fixed std
            raise BenchError("rot needs a fixed-std actor: keep sac.fixed_std set (its default 0.1)")
        return None

    # ---- behaviour cloning and the actor loss ---------------------------------------------------
    def _demo_nll(self, agent, size: int) -> torch.Tensor:
        """-log N(a_demo; mu(s_demo), std) of a batch of demo steps, summed over action dims."""
        idx = torch.randint(0, len(self.demo_obs), (size,), generator=self.generator)
        mean, _ = agent.actor(self.demo_obs[idx], deterministic=True)
        std = agent.cfg.fixed_std
        z = (mean - self.demo_act[idx]) / std
        return (0.5 * z.pow(2) + math.log(std) + 0.5 * math.log(2 * math.pi)).sum(-1).mean()

    def pretrain_update(self, agent, batch, generator):
        loss = self._demo_nll(agent, agent.cfg.batch_size)
        agent.actor_optim.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(agent.actor.parameters(), agent.cfg.max_grad_norm, foreach=True)
        agent.actor_optim.step()
        return {"bc_loss": loss.detach()}

    def actor_loss(self, agent, batch, default, log_prob):
        if self.bc_actor is None:
            self.bc_actor = copy.deepcopy(agent.actor).requires_grad_(False)
        obs = batch["obs"]
        with torch.no_grad():
            mu_bc, _ = self.bc_actor(obs, deterministic=True)
            mu, _ = agent.actor(obs, deterministic=True)
            lam = (agent.q(obs, mu_bc).min(0).values > agent.q(obs, mu).min(0).values).float().mean()
        self._lambda = lam
        return (1 - lam) * default + self.cfg.bc_weight * lam * self._demo_nll(agent, len(obs))

    def relabel_episode(self, rows):
        return self.rewarder.relabel(rows)

    # ---- bookkeeping ----------------------------------------------------------------------------
    def train_metrics(self) -> dict[str, float]:
        return {"q_filter_lambda": float(self._lambda), "ot_reward_scale": float(self.rewarder.scale or 0.0)}

    def resolved(self) -> dict:
        return {"bc_updates": self.cfg.bc_updates, "bc_weight": self.cfg.bc_weight, "demos": self.num_demos,
                "demo_steps": len(self.demo_obs)}

    def state_dict(self) -> dict:
        return {"bc_actor": None if self.bc_actor is None else self.bc_actor.state_dict(),
                "scale": self.rewarder.scale}

    def load_state_dict(self, state: dict) -> None:
        self.rewarder.scale = state["scale"]
        if state["bc_actor"] is not None:
            self.bc_actor = copy.deepcopy(self.agent.actor).requires_grad_(False)
            self.bc_actor.load_state_dict(state["bc_actor"])

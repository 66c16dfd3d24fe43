"""``rot``: ROT (Haldar et al. 2022), a behaviour-cloned actor fine-tuned on optimal-transport
rewards, regularised toward its BC self where the critic prefers it.

As the Policy Decorator paper runs it (``appendix:baselines``; methods_spec section 8), on
states: the actor is the pre-trained base (``methods.finetune``, LoRA as ``sac_finetune``) and
``pi_BC`` a frozen copy of it, i.e. the base itself; DrQ-v2 updates (``run_defaults``: fixed-std
0.1 exploration, noise clipped at 0.3, 3-step returns, no entropy); a critic with a one-layer
trunk (Linear + LayerNorm + tanh, ``sac.critic_trunk``), whose target copy, refreshed every
``trunk_refresh`` env steps (ROT's code), gives the features of the transport reward. The env's
success reward is not used: each training episode is rewarded by optimal transport to the demos
when it ends (``methods.ot_reward``). The actor loss is

    (1 - lambda) * -min Q(s, pi(s)) + bc_weight * lambda * -log N(a_demo; mu(s_demo), 0.1)

with the BC term over the base's whole output window (BeT predicts an action at every position
of its context), std 0.1 in env-action units as ROT's (as the exploration noise, whatever the
base's ``action_scale``), and lambda the soft Q-filter, the share of the batch's states where
min Q(s, a_BC) > min Q(s, a_pi), a_BC the frozen BC actor's mean and a_pi the very clipped
sample the actor loss scores (ROT's code, ``potil.py`` ``update_actor``). ``method.actor=fresh``
is the original ROT's own actor: a new MLP behaviour-cloned for ``bc_updates`` updates before
the first env step. ROT's image encoder and 1024-wide networks are not used: states, and the
shared 3x256 networks.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import numpy as np
import torch

from methods.finetune import BaseActorMethod, FinetuneOptions, demo_windows
from methods.method import register_method
from methods.offline import method_demos
from methods.ot_reward import OTOptions, OTRewarder
from tasks.errors import BenchError


@dataclass
class ROTOptions(FinetuneOptions, OTOptions):
    """Args:
    bc_updates: with ``actor=fresh``, behaviour-cloning updates of the new actor before the first
        env step (ROT's BC actor); the base needs none.
    bc_weight: weight of the BC term in the actor loss (ROT: 0.03).
    trunk_refresh: env steps between refreshes of the target trunk the transport reward reads (ROT: 10k).
    actor, lora_rank, lora_alpha, init_log_std: the fine-tuned base actor (``methods.finetune``).
    """

    bc_updates: int = 5000
    bc_weight: float = 0.03
    trunk_refresh: int = 10_000

    def __post_init__(self):
        FinetuneOptions.__post_init__(self)
        OTOptions.__post_init__(self)
        if self.bc_updates < 1 or self.bc_weight < 0 or self.trunk_refresh < 1:
            raise ValueError("bc_updates and trunk_refresh must be >= 1 and bc_weight >= 0")


@register_method
class ROT(BaseActorMethod):
    name = "rot"
    description = "ROT: the base fine-tuned on optimal-transport rewards with a soft Q-filtered BC term"
    Config = ROTOptions
    run_defaults = ("sac.fixed_std=0.1", "sac.n_step=3", "sac.entropy_backup=False", "sac.critic_trunk=50")
    relabels_episodes = True

    def __init__(self, cfg: ROTOptions, ctx):
        super().__init__(cfg, ctx)
        dataset = method_demos(self)
        self.rewarder = OTRewarder(dataset, cfg.sinkhorn_epsilon, cfg.sinkhorn_iters, cfg.reward_scale)
        self.num_demos = dataset.num_episodes
        # BC targets: each demo step's actor input and the actions of its output window
        windows, targets = [], []
        for e in dataset.episodes:
            obs = torch.from_numpy(np.asarray(e.observations, np.float32))
            actions = torch.from_numpy(np.asarray(e.actions, np.float32)).clamp(-1, 1)
            if self.fresh:
                windows.append(obs)
                targets.append(actions[:, None])
            else:
                windows.append(demo_windows(self.base.norm.obs(obs), self.history).flatten(1))
                targets.append(demo_windows(actions, self.history))
        self.demo_in, self.demo_act = torch.cat(windows), torch.cat(targets)  # (n, in), (n, T, A) env units
        self.bc_actor = None  # pi_BC, copied at the first online update
        self.trunk_target = None  # the critic trunk's copy the transport reward reads
        self._decisions, self._refreshed_at = 0, None
        self._lambda = torch.zeros(())
        self._pi_sample = None  # the actor loss's sample, caught by ``critic_action``

    @property
    def pretrain_updates(self) -> int:
        return self.cfg.bc_updates if self.fresh else 0

    def make_actor(self, sac_cfg):
        if sac_cfg.fixed_std is None:  # its BC term is the likelihood under that fixed std
            raise BenchError("rot needs a fixed-std actor: keep sac.fixed_std set (its default 0.1)")
        if sac_cfg.critic_trunk is None:  # the transport reward's features
            raise BenchError("rot computes its reward on the critic's trunk: keep sac.critic_trunk set (its default 50)")
        return super().make_actor(sac_cfg)

    # ---- behaviour cloning and the actor loss ---------------------------------------------------
    def _window_means(self, actor, x: torch.Tensor) -> torch.Tensor:
        """(B, T, A): the actor's deterministic action at each position of its output window
        (BeT: every position of the context; other actors: the last step only)."""
        if self.fresh:
            return actor(x, deterministic=True)[0][:, None]
        model = actor.model
        window = x.view(len(x), self.history, self.obs_dim)
        if hasattr(model, "window_parts"):
            shift, pre = model.window_parts(window)
            return shift + model.squash(pre)
        return actor(x, deterministic=True)[0][:, None]

    def _demo_nll(self, agent, size: int) -> torch.Tensor:
        """-log N(a_demo; mu(s_demo), std) in env-action units over a batch of demo steps' output
        windows, summed over action dims and window positions."""
        idx = torch.randint(0, len(self.demo_in), (size,), generator=self.generator)
        mean = self._window_means(agent.actor, self.demo_in[idx])
        target = self.demo_act[idx][:, -mean.shape[1]:]
        if self.fresh:
            error = mean - target
        else:  # ROT's std is in env-action units, not the scaled head's
            error = agent.actor.env_delta(mean - agent.actor.actor_units(target))
        std = agent.cfg.fixed_std
        z = error / std
        return (0.5 * z.pow(2) + math.log(std) + 0.5 * math.log(2 * math.pi)).sum((-1, -2)).mean()

    def pretrain_update(self, agent, batch, generator):
        loss = self._demo_nll(agent, agent.cfg.batch_size)
        agent.actor_optim.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(agent.actor.parameters(), agent.cfg.max_grad_norm, foreach=True)
        agent.actor_optim.step()
        return {"bc_loss": loss.detach()}

    def critic_action(self, actor_out, batch, next_state):
        if not next_state and actor_out.requires_grad:  # only the actor loss's sample carries a gradient
            self._pi_sample = actor_out
        return actor_out

    def actor_loss(self, agent, batch, default, log_prob):
        if self.bc_actor is None:
            self.bc_actor = copy.deepcopy(agent.actor).requires_grad_(False)
        if self._pi_sample is None:
            raise RuntimeError("rot's Q-filter needs the actor loss's sample: critic_action was not called on it")
        obs, x = batch["obs"], self.actor_input(batch["obs"], batch, next_state=False)
        with torch.no_grad():  # ROT's filter: the BC actor's mean against the sample the loss scores
            a_bc, _ = self.bc_actor(x, deterministic=True)
            a_pi, self._pi_sample = self._pi_sample.detach(), None
            lam = (agent.q(obs, a_bc).min(0).values > agent.q(obs, a_pi).min(0).values).float().mean()
        self._lambda = lam
        return (1 - lam) * default + self.cfg.bc_weight * lam * self._demo_nll(agent, len(obs))

    # ---- the transport reward on the critic's target trunk --------------------------------------
    def act(self, obs, mode, step):
        self._decisions = step
        return super().act(obs, mode, step)

    def _encode(self, obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return self.trunk_target(torch.from_numpy(obs)).numpy()

    def relabel_episode(self, rows):
        env_steps = self._decisions * self.chunk
        if self._refreshed_at is None or env_steps - self._refreshed_at >= self.cfg.trunk_refresh:
            self.trunk_target = copy.deepcopy(self.agent.critic_target.trunk).requires_grad_(False)
            self._refreshed_at = env_steps
            self.rewarder.set_encoder(self._encode)
        return self.rewarder.relabel(rows)

    # ---- bookkeeping ----------------------------------------------------------------------------
    def train_metrics(self) -> dict[str, float]:
        return {**super().train_metrics(), "q_filter_lambda": float(self._lambda),
                "ot_reward_scale": float(self.rewarder.scale or 0.0)}

    def resolved(self) -> dict:
        return {**super().resolved(), "bc_updates": self.pretrain_updates, "bc_weight": self.cfg.bc_weight,
                "demos": self.num_demos, "demo_steps": len(self.demo_in), "bc_window": self.demo_act.shape[1]}

    def to(self, device):
        """The demonstrations the BC term reads on the learner's device."""
        self.demo_in, self.demo_act = self.demo_in.to(device), self.demo_act.to(device)

    def state_dict(self) -> dict:
        return {**super().state_dict(), "bc_actor": None if self.bc_actor is None else self.bc_actor.state_dict(),
                "scale": self.rewarder.scale, "trunk_target": None if self.trunk_target is None else
                self.trunk_target.state_dict(), "refreshed_at": self._refreshed_at, "decisions": self._decisions}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.rewarder.scale, self._refreshed_at, self._decisions = state["scale"], state["refreshed_at"], state["decisions"]
        if state["bc_actor"] is not None:
            self.bc_actor = copy.deepcopy(self.agent.actor).requires_grad_(False).to(self.demo_in.device)
            self.bc_actor.load_state_dict(state["bc_actor"])
        if state["trunk_target"] is not None:
            self.trunk_target = copy.deepcopy(self.agent.critic_target.trunk).requires_grad_(False)
            self.trunk_target.load_state_dict(state["trunk_target"])
            self.rewarder.set_encoder(self._encode)

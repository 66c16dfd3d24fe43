"""DSRL-NA's update (Wagenmaker et al. 2025, arXiv 2506.15799, "noise aliasing"): the agent the
``dsrl_na`` method hands the engine in place of SAC's.

Two critics and a noise policy pi_W(w | s):
- **action critic** Q^A(s, a), on the executed chunk a (the buffer's ``actor_out``): SAC's TD
  target with a' the base's DDIM chunk from noise w' ~ pi_W(s') at the window of s' and the entropy
  term of w' (n-step rows carry their own discount);
- **noise critic** Q^W(s, w), distilled from it: w ~ N(0, I) (the base's own prior), a = the base's
  DDIM chunk from w at the window of s, each head k regressed on Q^A_k(s, a) (``distill_ratio``
  steps per update);
- **noise policy** (``noise_policy``, starting at std 1): SAC's actor loss beta log pi_W(w|s) - min_k Q^W_k(s, w), with automatic entropy
  tuning; Q^W also scores the aliased noises the base maps to the same chunk alike, which is what
  lets the policy learn from every transition whatever noise produced it.

Noises are in the policy's units (w / magnitude, tanh-bounded); the base decodes ``magnitude * u``.
"""

from __future__ import annotations

import copy
import math

import torch
from torch import nn
from torch.nn import functional as F

from methods.sac import EnsembleMLP, SquashedGaussianActor, adam


def noise_policy(sac, in_dim: int, noise_dim: int) -> SquashedGaussianActor:
    """SAC's squashed Gaussian over the noise, its log-std head starting at 0 (std 1: SB3's actor,
    which DSRL uses, starts there) instead of the engine's near-deterministic start: from the first
    decision u = tanh(N(~0, 1)), a spread like the base's own noise, not one fixed noise."""
    lo, hi = sac.log_std_min, sac.log_std_max
    if not lo < 0 < hi:
        raise ValueError(f"the noise policy starts at log-std 0: it needs log_std_min < 0 < log_std_max, got {lo}, {hi}")
    actor = SquashedGaussianActor(in_dim, noise_dim, sac.hidden, (lo, hi))
    with torch.no_grad():  # log_std = lo + (hi - lo) (tanh(b) + 1) / 2 = 0
        actor.log_std.bias.fill_(math.atanh(2 * (0 - lo) / (hi - lo) - 1))
    return actor


class NoiseAliasedAgent(nn.Module):
    """pi_W, Q^A with its Polyak target, Q^W, the entropy coefficient and their optimisers (Adam at
    the shared SAC settings' learning rates). ``update`` has the engine's agent signature; the method
    supplies ``decode(window, noise) -> executed chunk`` (the frozen base's DDIM) and ``magnitude``.

    Args:
        sac: the run's SAC settings (widths, LayerNorm, critics, rates, tau, gamma, entropy, clip).
        obs_dim / noise_dim / action_dim: observation, noise (pred_horizon * A) and executed-chunk widths.
        distill_ratio: noise-critic steps per update (DSRL: 10 per 20 gradient steps, 0.5).
    """

    def __init__(self, sac, obs_dim: int, noise_dim: int, action_dim: int, distill_ratio: float):
        super().__init__()
        self.cfg, self.noise_dim, self.distill_ratio = sac, noise_dim, distill_ratio
        self.actor = noise_policy(sac, obs_dim, noise_dim)
        self.critic = EnsembleMLP(sac.num_critics, obs_dim + action_dim, sac.hidden, sac.critic_layer_norm)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.noise_critic = EnsembleMLP(sac.num_critics, obs_dim + noise_dim, sac.hidden, sac.critic_layer_norm)
        self.log_entropy_coef = nn.Parameter(torch.tensor(math.log(sac.init_entropy_coef)))
        self.target_entropy = float(-noise_dim if sac.target_entropy is None else sac.target_entropy)
        self.updates = 0  # the distillation cadence, checkpointed with the weights (``get_extra_state``)
        self.actor_optim = adam(self.actor.parameters(), sac.actor_lr, sac)
        self.critic_optim = adam(self.critic.parameters(), sac.critic_lr, sac)
        self.noise_critic_optim = adam(self.noise_critic.parameters(), sac.critic_lr, sac)
        self.entropy_optim = adam([self.log_entropy_coef], sac.critic_lr if sac.entropy_lr is None else sac.entropy_lr,
                                  sac)

    def get_extra_state(self) -> dict:
        return {"updates": self.updates}

    def set_extra_state(self, state: dict) -> None:
        self.updates = int(state["updates"])

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"actor_optim": self.actor_optim, "critic_optim": self.critic_optim,
                "noise_critic_optim": self.noise_critic_optim, "entropy_optim": self.entropy_optim}

    @property
    def entropy_coef(self) -> torch.Tensor:
        return self.log_entropy_coef.detach().exp()

    def update(self, batch: dict[str, torch.Tensor], method, generator: torch.Generator,
               actor: bool = True) -> dict[str, torch.Tensor]:
        cfg, beta = self.cfg, self.entropy_coef
        obs = batch["obs"]
        with torch.no_grad():  # Q^A's target: the base's chunk from the policy's noise at s'
            u_next, log_prob_next = self.actor(batch["next_obs"], generator)
            a_next = method.decode(batch["window_next"], method.magnitude * u_next)
            q_next = self.critic_target(torch.cat([batch["next_obs"], a_next], -1)).min(0).values
            if cfg.entropy_backup:
                q_next = q_next - beta * log_prob_next
            discount = batch["discount"] if "discount" in batch else cfg.gamma
            target = batch["reward"] + discount * (1 - batch["terminated"]) * q_next
        q_data = self.critic(torch.cat([obs, batch["actor_out"]], -1))
        critic_loss = F.mse_loss(q_data, target.expand_as(q_data), reduction="none").mean(1).sum()
        self.critic_optim.zero_grad(set_to_none=True)
        critic_loss.backward()
        critic_grad = self.critic.clip_member_grads(cfg.max_grad_norm)
        self.critic_optim.step()

        zero = torch.zeros((), device=obs.device)
        actor_loss = entropy_loss = log_prob_mean = zero
        if actor:  # SAC on the noise critic
            u, log_prob = self.actor(obs, generator)
            q_pi = self.noise_critic(torch.cat([obs, u], -1), frozen=True).min(0).values
            actor_loss = (beta * log_prob - q_pi).mean()
            self.actor_optim.zero_grad(set_to_none=True)
            actor_loss.backward()
            nn.utils.clip_grad_norm_(self.actor.parameters(), cfg.max_grad_norm, foreach=True)
            self.actor_optim.step()
            log_prob_mean = log_prob.detach().mean()
            if cfg.autotune:
                entropy_loss = -(self.log_entropy_coef * (log_prob.detach() + self.target_entropy)).mean()
                self.entropy_optim.zero_grad(set_to_none=True)
                entropy_loss.backward()
                self.entropy_optim.step()
        with torch.no_grad():
            torch._foreach_lerp_(list(self.critic_target.parameters()), list(self.critic.parameters()), cfg.tau)

        done = self.updates
        steps = math.floor(self.distill_ratio * (done + 1)) - math.floor(self.distill_ratio * done)
        distill = zero
        for _ in range(steps):
            distill = self.distill(batch, method, generator)
        self.updates += 1
        return {"critic_loss": critic_loss.detach(), "noise_critic_loss": distill, "actor_loss": actor_loss.detach(),
                "entropy_loss": entropy_loss.detach(), "entropy_coef": beta, "log_prob": log_prob_mean,
                "q_mean": q_data.detach().mean(), "critic_grad_norm": critic_grad.max()}

    def distill(self, batch: dict[str, torch.Tensor], method, generator: torch.Generator) -> torch.Tensor:
        """One step of Q^W toward Q^A on the batch's states: w ~ N(0, I), a = the base's DDIM chunk
        from w; each head k regressed on Q^A_k(s, a). Returns the detached loss."""
        obs = batch["obs"]
        with torch.no_grad():
            w = torch.randn(len(obs), self.noise_dim, generator=generator, device=obs.device)
            target = self.critic(torch.cat([obs, method.decode(batch["window"], w)], -1))
        q_noise = self.noise_critic(torch.cat([obs, w / method.magnitude], -1))
        loss = F.mse_loss(q_noise, target, reduction="none").mean(1).sum()
        self.noise_critic_optim.zero_grad(set_to_none=True)
        loss.backward()
        self.noise_critic.clip_member_grads(self.cfg.max_grad_norm)
        self.noise_critic_optim.step()
        return loss.detach()

"""The on-policy PPO core (``--set backbone=ppo``; the paper's ``appendix:ppo``), beside the SAC one.

The engine collects ``ppo.rollout`` decisions in every env with the current policy (the same
envs, method hooks, evaluation, checkpoints and run directory as SAC), then runs ``ppo.epochs``
passes of clipped-surrogate minibatch updates over them and starts the next rollout. Advantages
are GAE(lambda) on the per-env sequences, bootstrapping with V(s') on every row (the true final
observation where an episode ended, so truncations and checkpoint cuts bootstrap like SAC's)
and stopping the recursion where an episode ended. Old log-probs are computed once at the start
of an update: the actor has not changed since it collected the rollout.

A compact clipped PPO with GAE written here, not stable-baselines3's: SB3's ``RolloutBuffer``
and policies are numpy- and gym-bound and own their networks, while this engine's buffer and
checkpoints are torch and the actors are the methods' own (the residual actor, the fine-tuned
base). Methods choose which rows carry a policy gradient (``Method.ppo_weight``: Policy
Decorator's masked decisions executed the base alone, not a residual sample).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from methods.sac import _mlp, squashed_sample


@dataclass
class PPOConfig:
    """PPO settings (``--set ppo.KEY=V`` with ``--set backbone=ppo``).

    Args:
        rollout: decisions per env between updates.
        epochs: passes over each rollout.
        minibatch: rows per gradient step.
        lr: Adam learning rate of actor and value network.
        clip: the surrogate's ratio clip.
        gae_lambda: GAE's lambda (gamma is ``sac.gamma``, shared with the SAC core).
        value_coef / entropy_coef: weights of the value loss and of the entropy bonus (estimated
            as -log pi of the sampled actions: a squashed Gaussian has no closed form).
        max_grad_norm: gradient-norm clip of actor and value network together.
        init_log_std: starting log-std of ``GaussianActor`` (state independent, pre-tanh units):
            the residual of Policy Decorator and Residual RL, which starts at zero (and Policy
            Decorator scales by alpha), so -1 explores without moving the base far.
            ``ppo_finetune``'s actor is the base itself and starts at ``method.init_log_std``
            (-5, ``methods.finetune``): there the noise lands on the base's own action.
        hidden: hidden widths of the PPO actor and the value network.
    """

    rollout: int = 256
    epochs: int = 8
    minibatch: int = 256
    lr: float = 3e-4
    clip: float = 0.2
    gae_lambda: float = 0.95
    value_coef: float = 0.5
    entropy_coef: float = 0.0
    max_grad_norm: float = 0.5
    init_log_std: float = -1.0
    hidden: tuple[int, ...] = (256, 256, 256)

    def __post_init__(self):
        for name in ("rollout", "epochs", "minibatch"):
            if getattr(self, name) < 1:
                raise ValueError(f"ppo.{name} must be >= 1, got {getattr(self, name)}")
        if self.lr <= 0 or self.clip <= 0 or not 0 <= self.gae_lambda <= 1 or self.max_grad_norm <= 0:
            raise ValueError("ppo.lr, ppo.clip and ppo.max_grad_norm must be > 0 and ppo.gae_lambda in [0, 1]")


def gae(reward: torch.Tensor, value: torch.Tensor, next_value: torch.Tensor, terminated: torch.Tensor,
        episode_end: torch.Tensor, gamma: float, lam: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(advantages, returns), each (T, N): delta_t = r_t + gamma (1 - term_t) V(s'_t) - V(s_t),
    A_t = delta_t + gamma lam (1 - end_t) A_{t+1}, returns = A + V."""
    delta = reward + gamma * (1 - terminated) * next_value - value
    advantage = torch.zeros_like(delta)
    after = torch.zeros_like(delta[0])
    for t in range(len(delta) - 1, -1, -1):
        after = delta[t] + gamma * lam * (1 - episode_end[t]) * after
        advantage[t] = after
    return advantage, advantage + value


def clipped_surrogate(log_prob: torch.Tensor, old_log_prob: torch.Tensor, advantage: torch.Tensor, clip: float,
                      weight: torch.Tensor | None = None) -> torch.Tensor:
    """-E_w[min(r A, clip(r, 1 - c, 1 + c) A)], r = exp(log_prob - old_log_prob)."""
    ratio = (log_prob - old_log_prob).exp()
    objective = torch.minimum(ratio * advantage, ratio.clamp(1 - clip, 1 + clip) * advantage)
    if weight is None:
        return -objective.mean()
    return -(objective * weight).sum() / weight.sum().clamp_min(1.0)


def squashed_log_prob(mean: torch.Tensor, log_std: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """log-prob of ``action`` = tanh(u), u ~ N(mean, exp(log_std)), summed over dims (the inverse
    of ``methods.sac.squashed_sample``; actions at the bound are read just inside it)."""
    u = torch.atanh(action.clamp(-1 + 1e-6, 1 - 1e-6))
    z = (u - mean) / log_std.exp()
    return (-0.5 * z.pow(2) - log_std - 0.5 * math.log(2 * math.pi)
            - 2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1)


class GaussianActor(nn.Module):
    """PPO's actor: an MLP mean (0.01-std output layer) and a state-independent log-std, squashed by tanh."""

    def __init__(self, in_dim: int, out_dim: int, hidden: tuple[int, ...], init_log_std: float):
        super().__init__()
        self.mean = _mlp([in_dim, *hidden, out_dim])
        nn.init.orthogonal_(self.mean[-1].weight, gain=0.01)
        nn.init.zeros_(self.mean[-1].bias)
        self.log_std = nn.Parameter(torch.full((out_dim,), float(init_log_std)))

    def forward(self, x, generator=None, deterministic=False, clip_noise=False):
        mean = self.mean(x)
        if deterministic:
            return torch.tanh(mean), None
        return squashed_sample(mean, self.log_std.expand_as(mean), generator)

    def log_prob(self, x: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        mean = self.mean(x)
        return squashed_log_prob(mean, self.log_std.expand_as(mean), action)


class PPOAgent(nn.Module):
    """Actor (a method's own, with ``log_prob(x, action)``, or ``GaussianActor``), value network, one optimiser."""

    def __init__(self, cfg: PPOConfig, gamma: float, actor_in: int, actor_out: int, value_obs: int,
                 actor: nn.Module | None = None):
        super().__init__()
        self.cfg, self.gamma = cfg, gamma
        self.actor = actor if actor is not None else GaussianActor(actor_in, actor_out, cfg.hidden, cfg.init_log_std)
        self.value = _mlp([value_obs, *cfg.hidden, 1])
        self.params = [p for p in self.parameters() if p.requires_grad]
        self.optim = torch.optim.Adam(self.params, lr=cfg.lr, eps=1e-5, foreach=True)  # the loop's numbers, fewer ops

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"optim": self.optim}

    def v(self, obs: torch.Tensor) -> torch.Tensor:
        return self.value(obs).squeeze(-1)

    def update(self, rows: dict[str, torch.Tensor], num_envs: int, method,
               generator: torch.Generator) -> tuple[dict[str, torch.Tensor], int]:
        """PPO on one rollout (rows in collection order: decision t of env i at t * N + i);
        returns (mean losses as tensors, gradient steps taken)."""
        cfg, n = self.cfg, len(rows["reward"])
        steps = n // num_envs
        x = method.actor_input(rows["obs"], rows, next_state=False)
        with torch.no_grad():
            old_log_prob = self.actor.log_prob(x, rows["actor_out"])
            value, next_value = self.v(rows["obs"]), self.v(rows["next_obs"])
            shape = (steps, num_envs)
            advantage, returns = gae(
                rows["reward"].view(shape), value.view(shape), next_value.view(shape), rows["terminated"].view(shape),
                rows["episode_end"].view(shape), self.gamma, cfg.gae_lambda)
            advantage, returns = advantage.flatten(), returns.flatten()
        weight = method.ppo_weight(rows)
        sums = {key: torch.zeros((), device=x.device)
                for key in ("policy_loss", "value_loss", "entropy", "clip_fraction", "approx_kl")}
        count = 0
        for _ in range(cfg.epochs):
            order = torch.randperm(n, generator=generator, device=generator.device)
            for start in range(0, n, cfg.minibatch):
                idx = order[start:start + cfg.minibatch]
                log_prob = self.actor.log_prob(x[idx], rows["actor_out"][idx])
                adv = advantage[idx]
                w = torch.ones_like(adv) if weight is None else weight[idx]
                # normalised over the rows that carry a gradient (weighted: no host sync)
                count_w = w.sum().clamp_min(1.0)
                mean = (adv * w).sum() / count_w
                std = ((adv - mean).pow(2) * w).sum().div((count_w - 1).clamp_min(1.0)).sqrt()
                adv = (adv - mean) / (std + 1e-8)
                policy_loss = clipped_surrogate(log_prob, old_log_prob[idx], adv, cfg.clip,
                                                None if weight is None else w)
                value_loss = 0.5 * (self.v(rows["obs"][idx]) - returns[idx]).pow(2).mean()
                entropy = -log_prob.mean()
                loss = policy_loss + cfg.value_coef * value_loss - cfg.entropy_coef * entropy
                self.optim.zero_grad(set_to_none=True)
                loss.backward()
                nn.utils.clip_grad_norm_(self.params, cfg.max_grad_norm, foreach=True)
                self.optim.step()
                with torch.no_grad():
                    log_ratio = log_prob - old_log_prob[idx]
                    sums["policy_loss"] += policy_loss.detach()
                    sums["value_loss"] += value_loss.detach()
                    sums["entropy"] += entropy.detach()
                    sums["clip_fraction"] += ((log_ratio.exp() - 1).abs() > cfg.clip).float().mean()
                    sums["approx_kl"] += ((log_ratio.exp() - 1) - log_ratio).mean()
                count += 1
        return {k: v / count for k, v in sums.items()}, count

"""The SAC core every online method shares: networks, losses and one update step.

Networks follow the Policy Decorator code (methods_spec section 0): a 3x256 ReLU actor with
mean and log-std heads (orthogonal init, std 0.01, so a fresh actor outputs ~0 with tiny
noise), a tanh-squashed Gaussian, twin 3x256 critics with Polyak targets, automatic entropy
tuning. The Polyak update is one fused foreach op, the actor loss goes through detached
critic weights, and nothing in an update waits on the host: losses stay tensors until the
engine logs them.

Methods customise the update through hooks on ``methods.method.Method`` (actor input, critic
action map, extra critic loss, actor loss), never by copying it; the agent calls the hooks, the
hooks never call back into the update.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F


@dataclass
class SACConfig:
    """SAC settings (paper appendix ``tab:shared_hp``; official code notes 1.7).

    Args:
        gamma: discount per decision (per chunk for chunked bases).
        tau: Polyak rate of the target critics.
        batch_size: transitions per update.
        actor_lr / critic_lr: Adam learning rates (the entropy coefficient uses critic_lr).
        training_freq: collected decisions (summed over envs) between rounds of updates.
        utd: updates per collected decision; a round runs ``training_freq * utd`` updates.
        learning_starts: decisions collected (random residual) before the first update.
        hidden: hidden widths of actor and critics.
        num_critics: size of the critic ensemble (2 = twin critics).
        max_grad_norm: gradient-norm clip per network.
        init_entropy_coef: starting entropy coefficient (official: 1.0).
        autotune: learn the entropy coefficient toward ``target_entropy``.
        target_entropy: None means -(actor output dim).
        log_std_min / log_std_max: range the log-std head is squashed into.
        buffer_size: replay capacity in decisions; None keeps every transition of the run.
        entropy_backup: subtract beta log pi(a'|s') in the TD target (SAC; off for DDPG-style
            methods such as ROT and FISH).
        entropy_lr: Adam learning rate of the entropy coefficient (None: critic_lr, as the official
            code; a larger one lets a start at 1.0 settle within a CPU-sized run).
        critic_warmup: updates of the critics alone before the actor's first update (0: the paper's;
            on Pen it only delays the early collapse, results/collapse_study).
        critic_layer_norm: LayerNorm after each hidden layer of the critics (RLPD's critic; off: the
            paper's plain MLP). It bounds how far Q extrapolates to actions the buffer lacks; on Pen
            it halves and shortens Policy Decorator's early dip (results/collapse_study).
        n_step: bootstrap after n decisions, with their discounted reward sum (1: the paper's
            1-step target; ROT uses 3). Uncorrected for the policy that acted, as DrQ-v2 and ROT.
        target_subset: the TD target's min runs over this many critics drawn at random per update
            (None: all of them, SAC's twin min; RLPD: 2 of its 10).
        actor_q: how the actor loss combines the critics, ``min`` (SAC) or ``mean`` (RLPD).
        target_samples: actions sampled at s' for the TD target, which takes the max over them
            (1: SAC's single sample; CQL's max backup: 10).
        fixed_std: None: SAC's learned std; a number: DrQ-v2's fixed-std exploration (ROT, FISH):
            the actor outputs tanh(mean) plus N(0, fixed_std) noise, no entropy term anywhere.
        critic_trunk: None: the critics read the observation; a width: one shared trunk layer
            (Linear + LayerNorm + tanh) to that many features first (ROT, whose transport reward
            is computed on a target copy of it).
        noise_clip: with ``fixed_std``, the noise of the target's and the actor loss's samples is
            clipped to +-noise_clip (DrQ-v2's target smoothing); exploration noise is not.
        actor_target: a Polyak copy of the actor (rate ``tau``, stepped with each actor update) samples
            the TD target's a' (TD3's target policy; ResFiT); off: the actor itself (SAC, DrQ-v2).
        actor_every: the actor (and its target) learn on every k-th update only, the critics on
            all (TD3's delayed policy updates; ResFiT: one actor update per 4); 1: every update.
        actor_loss_noise: the actor loss scores a sample of the actor (SAC; DrQ-v2's clipped noise
            with ``fixed_std``); off: its deterministic output (TD3's deterministic policy
            gradient; ResFiT).
        fused_adam: one fused Adam kernel per optimiser instead of the multi-tensor (foreach) Adam,
            which gives the plain loop's numbers bit for bit; fused rounds differently (~3e-8 per
            step), so it is an option (``benchmarks/update_profile.py`` measures it).
    """

    gamma: float = 0.97
    tau: float = 0.01
    batch_size: int = 1024
    actor_lr: float = 1e-4
    critic_lr: float = 1e-4
    training_freq: int = 64
    utd: float = 0.25
    learning_starts: int = 8000
    hidden: tuple[int, ...] = (256, 256, 256)
    num_critics: int = 2
    max_grad_norm: float = 50.0
    init_entropy_coef: float = 1.0
    autotune: bool = True
    target_entropy: float | None = None
    log_std_min: float = -20.0
    log_std_max: float = 2.0
    buffer_size: int | None = None
    entropy_backup: bool = True
    entropy_lr: float | None = None
    critic_warmup: int = 0
    critic_layer_norm: bool = False
    n_step: int = 1
    target_subset: int | None = None
    actor_q: str = "min"
    target_samples: int = 1
    fixed_std: float | None = None
    noise_clip: float = 0.3
    critic_trunk: int | None = None
    actor_target: bool = False
    actor_every: int = 1
    actor_loss_noise: bool = True
    fused_adam: bool = False

    def __post_init__(self):
        if not 0 < self.gamma <= 1:
            raise ValueError(f"gamma must be in (0, 1], got {self.gamma}")
        if not 0 < self.tau <= 1:
            raise ValueError(f"tau must be in (0, 1], got {self.tau}")
        for name in ("batch_size", "training_freq", "num_critics", "n_step", "target_samples", "actor_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.hidden or min(self.hidden) < 1:
            raise ValueError(f"hidden must list positive widths, got {self.hidden}")
        if self.log_std_min >= self.log_std_max:
            raise ValueError(f"log_std_min must be < log_std_max, got {self.log_std_min} >= {self.log_std_max}")
        if self.utd <= 0 or self.init_entropy_coef <= 0 or self.learning_starts < 0:
            raise ValueError("utd and init_entropy_coef must be > 0 and learning_starts >= 0")
        if (self.entropy_lr is not None and self.entropy_lr <= 0) or self.critic_warmup < 0:
            raise ValueError("entropy_lr must be > 0 and critic_warmup >= 0")
        if self.target_subset is not None and not 1 <= self.target_subset <= self.num_critics:
            raise ValueError(f"target_subset must be in [1, num_critics={self.num_critics}], got {self.target_subset}")
        if (self.fixed_std is not None and self.fixed_std <= 0) or self.noise_clip <= 0:
            raise ValueError("fixed_std and noise_clip must be > 0")
        if self.critic_trunk is not None and self.critic_trunk < 1:
            raise ValueError(f"critic_trunk must be >= 1, got {self.critic_trunk}")
        if self.actor_q not in ("min", "mean"):
            raise ValueError(f"actor_q must be min or mean, got {self.actor_q!r}")

    @property
    def updates_per_round(self) -> int:
        return max(1, round(self.training_freq * self.utd))


def _mlp(sizes: list[int], layer_norm: bool = False) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            if layer_norm:
                layers.append(nn.LayerNorm(sizes[i + 1]))
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class SquashedGaussianActor(nn.Module):
    """MLP -> (mean, log-std) -> tanh(Normal) in [-1, 1]^out_dim."""

    def __init__(self, in_dim: int, out_dim: int, hidden: tuple[int, ...], log_std_range: tuple[float, float]):
        super().__init__()
        self.trunk = nn.Sequential(_mlp([in_dim, *hidden]), nn.ReLU())
        self.mean = nn.Linear(hidden[-1], out_dim)
        self.log_std = nn.Linear(hidden[-1], out_dim)
        for head in (self.mean, self.log_std):  # starts near a zero, near-deterministic output
            nn.init.orthogonal_(head.weight, gain=0.01)
            nn.init.zeros_(head.bias)
        self.log_std_min, self.log_std_max = log_std_range

    def forward(self, x: torch.Tensor, generator: torch.Generator | None = None, deterministic: bool = False,
                clip_noise: bool = False) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Returns (action in [-1, 1], log-prob or None when deterministic). ``clip_noise`` is
        for the fixed-std actor's signature (a squashed Gaussian needs no clip)."""
        h = self.trunk(x)
        mean = self.mean(h)
        if deterministic:
            return torch.tanh(mean), None
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (torch.tanh(self.log_std(h)) + 1)
        return squashed_sample(mean, log_std, generator)


def squashed_sample(mean: torch.Tensor, log_std: torch.Tensor,
                    generator: torch.Generator | None) -> tuple[torch.Tensor, torch.Tensor]:
    """a = tanh(u), u ~ N(mean, exp(log_std)): (a, log-prob of a summed over dims)."""
    noise = torch.randn(mean.shape, generator=generator, device=mean.device)
    u = mean + log_std.exp() * noise
    # log N(u) - log|d tanh(u)/du|, the latter written stably as 2(log 2 - u - softplus(-2u))
    log_prob = (-0.5 * noise.pow(2) - log_std - 0.5 * math.log(2 * math.pi)
                - 2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1)
    return torch.tanh(u), log_prob


class FixedStdActor(nn.Module):
    """MLP -> tanh(mean), explored with fixed-std Gaussian noise (DrQ-v2, as ROT and FISH):
    a = clip(tanh(mean) + std * eps, -1, 1), the clip straight-through for gradients (DrQ-v2's
    truncated normal), eps clipped to +-noise_clip where asked. Its log-prob is 0: no entropy."""

    def __init__(self, in_dim: int, out_dim: int, hidden: tuple[int, ...], std: float, noise_clip: float):
        super().__init__()
        self.trunk = nn.Sequential(_mlp([in_dim, *hidden]), nn.ReLU())
        self.mean = nn.Linear(hidden[-1], out_dim)
        nn.init.orthogonal_(self.mean.weight, gain=0.01)  # starts near a zero output, as the SAC actor
        nn.init.zeros_(self.mean.bias)
        self.std, self.noise_clip = std, noise_clip

    def forward(self, x: torch.Tensor, generator: torch.Generator | None = None, deterministic: bool = False,
                clip_noise: bool = False) -> tuple[torch.Tensor, torch.Tensor | None]:
        mean = torch.tanh(self.mean(self.trunk(x)))
        if deterministic:
            return mean, None
        return fixed_std_sample(mean, self.std, self.noise_clip if clip_noise else None, generator)


def fixed_std_sample(mean: torch.Tensor, std: float, noise_clip: float | None,
                     generator: torch.Generator | None) -> tuple[torch.Tensor, torch.Tensor]:
    """DrQ-v2's exploration: clip(mean + std * eps, -1, 1), eps clipped to +-noise_clip where given,
    the outer clip straight-through for gradients; log-prob 0 (no entropy term)."""
    noise = torch.randn(mean.shape, generator=generator, device=mean.device) * std
    if noise_clip is not None:
        noise = noise.clamp(-noise_clip, noise_clip)
    action = mean + noise
    action = action - action.detach() + action.detach().clamp(-1, 1)
    return action, torch.zeros(len(mean), device=mean.device)


def _frozen_forward(layers, h: torch.Tensor) -> torch.Tensor:
    """``layers`` applied with detached weights (gradients flow to ``h`` only)."""
    for layer in layers:
        if isinstance(layer, nn.Linear):
            h = F.linear(h, layer.weight.detach(), layer.bias.detach())
        elif isinstance(layer, nn.LayerNorm):
            h = F.layer_norm(h, layer.normalized_shape, layer.weight.detach(), layer.bias.detach(), layer.eps)
        else:
            h = layer(h)
    return h


class EnsembleMLP(nn.Module):
    """E independent MLPs on the same input: (B, in) -> (E, B). (A batched ``bmm`` version was
    no faster on CPU: the update costs the same 84 ms either way at batch 1024.) With ``trunk``
    = (obs_dim, features), the input's first obs_dim columns pass first through one shared
    layer, Linear + LayerNorm + tanh (DrQ-v2's and ROT's critic trunk)."""

    def __init__(self, ensemble: int, in_dim: int, hidden: tuple[int, ...], layer_norm: bool = False,
                 trunk: tuple[int, int] | None = None):
        super().__init__()
        member_in = in_dim if trunk is None else in_dim - trunk[0] + trunk[1]
        self.members = nn.ModuleList(_mlp([member_in, *hidden, 1], layer_norm) for _ in range(ensemble))
        for member in self.members:  # small last layer, as the official code
            nn.init.orthogonal_(member[-1].weight, gain=0.01)
            nn.init.zeros_(member[-1].bias)
        self.trunk_obs = None if trunk is None else trunk[0]
        self.trunk = None if trunk is None else nn.Sequential(nn.Linear(*trunk), nn.LayerNorm(trunk[1]), nn.Tanh())

    def forward(self, x: torch.Tensor, frozen: bool = False) -> torch.Tensor:
        """``frozen``: use detached weights (gradients flow to ``x`` only, as the actor loss needs)."""
        if self.trunk is not None:
            features = _frozen_forward(self.trunk, x[:, :self.trunk_obs]) if frozen else self.trunk(x[:, :self.trunk_obs])
            x = torch.cat([features, x[:, self.trunk_obs:]], -1)
        if not frozen:
            return torch.stack([member(x).squeeze(-1) for member in self.members])
        return torch.stack([_frozen_forward(member, x).squeeze(-1) for member in self.members])

    def clip_member_grads(self, max_norm: float) -> torch.Tensor:
        """Clip each member's gradient (and the shared trunk's) to ``max_norm``; no host sync."""
        norms = [nn.utils.clip_grad_norm_(m.parameters(), max_norm, foreach=True) for m in self.members]
        if self.trunk is not None:
            nn.utils.clip_grad_norm_(self.trunk.parameters(), max_norm, foreach=True)
        return torch.stack(norms)


def adam(params, lr: float, cfg: SACConfig, **kwargs) -> torch.optim.Adam:
    """Adam as the config asks: multi-tensor (the per-tensor loop's numbers, fewer ops) or fused."""
    return torch.optim.Adam(params, lr=lr, **({"fused": True} if cfg.fused_adam else {"foreach": True}), **kwargs)


class SACAgent(nn.Module):
    """Actor, critic ensemble, targets, entropy coefficient and their optimisers.

    With an ``encoder`` (DrQ-v2's recipe: ``rl_encoder=drq``) the observations are raw rows
    (state, then pixels) that the encoder turns into features: each update encodes the batch's
    s and s' with fresh random shifts, s with gradients from the critic loss alone (the encoder
    is in the critic's optimiser), s' without; the actor and its loss read the features detached.
    Acting goes through ``actor_features``."""

    def __init__(self, cfg: SACConfig, actor_in: int, actor_out: int, critic_obs: int, critic_act: int,
                 device: torch.device | str = "cpu", actor: nn.Module | None = None, encoder: nn.Module | None = None):
        """``actor``: a method's own actor (same call as ``SquashedGaussianActor``), else the default.
        ``encoder``: (B, critic_obs) raw observations -> (B, encoder.out_dim) features; the actor's
        input then begins with the observation's features in place of the observation."""
        super().__init__()
        self.cfg = cfg
        self.encoder, self.raw_obs_dim = encoder, critic_obs
        if encoder is not None:
            actor_in, critic_obs = actor_in - critic_obs + encoder.out_dim, encoder.out_dim
        if actor is not None:
            self.actor = actor
        elif cfg.fixed_std is None:
            self.actor = SquashedGaussianActor(actor_in, actor_out, cfg.hidden, (cfg.log_std_min, cfg.log_std_max))
        else:
            self.actor = FixedStdActor(actor_in, actor_out, cfg.hidden, cfg.fixed_std, cfg.noise_clip)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False) if cfg.actor_target else None
        trunk = None if cfg.critic_trunk is None else (critic_obs, cfg.critic_trunk)
        self.critic = EnsembleMLP(cfg.num_critics, critic_obs + critic_act, cfg.hidden, cfg.critic_layer_norm, trunk)
        self.critic_target = EnsembleMLP(cfg.num_critics, critic_obs + critic_act, cfg.hidden, cfg.critic_layer_norm,
                                         trunk)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.log_entropy_coef = nn.Parameter(torch.tensor(math.log(cfg.init_entropy_coef)))
        self.target_entropy = float(-actor_out if cfg.target_entropy is None else cfg.target_entropy)
        self.to(device)
        self.actor_optim = adam([p for p in self.actor.parameters() if p.requires_grad], cfg.actor_lr, cfg)
        critic_params = list(self.critic.parameters()) + ([] if encoder is None else list(encoder.parameters()))
        self.critic_optim = adam(critic_params, cfg.critic_lr, cfg)
        entropy_lr = cfg.critic_lr if cfg.entropy_lr is None else cfg.entropy_lr
        self.entropy_optim = adam([self.log_entropy_coef], entropy_lr, cfg)

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"actor_optim": self.actor_optim, "critic_optim": self.critic_optim,
                "entropy_optim": self.entropy_optim}

    @property
    def entropy_coef(self) -> torch.Tensor:
        return self.log_entropy_coef.detach().exp()

    def actor_features(self, actor_in: torch.Tensor) -> torch.Tensor:
        """The actor's input when acting: its leading raw observation encoded (no shift)."""
        if self.encoder is None:
            return actor_in
        with torch.no_grad():
            features = self.encoder(actor_in[:, :self.raw_obs_dim])
        return torch.cat([features, actor_in[:, self.raw_obs_dim:]], -1)

    def _encoded(self, batch: dict[str, torch.Tensor], generator: torch.Generator) -> dict[str, torch.Tensor]:
        """``batch`` with obs and next_obs as the encoder's features of shifted frames (s with
        gradients, s' without)."""
        obs = self.encoder(batch["obs"], generator, augment=True)
        with torch.no_grad():
            next_obs = self.encoder(batch["next_obs"], generator, augment=True)
        return {**batch, "obs": obs, "next_obs": next_obs}

    def q(self, obs: torch.Tensor, action: torch.Tensor, target: bool = False, frozen: bool = False) -> torch.Tensor:
        net = self.critic_target if target else self.critic
        return net(torch.cat([obs, action], -1), frozen=frozen)

    def update(self, batch: dict[str, torch.Tensor], method, generator: torch.Generator,
               actor: bool = True, target_samples: int | None = None,
               entropy_backup: bool | None = None) -> dict[str, torch.Tensor]:
        """One SAC update on ``batch``; the method supplies inputs, the critic action map and
        optional loss overrides; ``actor`` False updates the critics only; ``target_samples`` and
        ``entropy_backup`` override the config's TD target for this update (Cal-QL's offline
        phase). Returns detached loss tensors (no host sync)."""
        cfg = self.cfg
        beta = self.entropy_coef
        if self.encoder is not None:
            batch = self._encoded(batch, generator)
        with torch.no_grad():
            target = self.sac_target(batch, method, beta, generator, target_samples, entropy_backup)
        q_data = self.q(batch["obs"], method.critic_action(batch["actor_out"], batch, next_state=False))
        critic_loss = F.mse_loss(q_data, target.expand_as(q_data), reduction="none").mean(1).sum()
        critic_loss = critic_loss + method.critic_loss_extra(self, batch, generator)
        self.critic_optim.zero_grad(set_to_none=True)
        critic_loss.backward()
        critic_grad = self.critic.clip_member_grads(cfg.max_grad_norm)
        if self.encoder is not None:
            nn.utils.clip_grad_norm_(self.encoder.parameters(), cfg.max_grad_norm, foreach=True)
        self.critic_optim.step()

        if actor:
            if self.encoder is not None:
                batch = {**batch, "obs": batch["obs"].detach()}
            losses = self._actor_update(batch, method, generator, beta)
        else:
            zero = torch.zeros((), device=critic_loss.device)
            losses = dict.fromkeys(("actor_loss", "entropy_loss", "log_prob", "actor_grad_norm"), zero)

        with torch.no_grad():
            torch._foreach_lerp_(list(self.critic_target.parameters()), list(self.critic.parameters()), cfg.tau)
        return {"critic_loss": critic_loss.detach(), "entropy_coef": beta, "q_mean": q_data.detach().mean(),
                "critic_grad_norm": critic_grad.max(), **losses}

    def _actor_update(self, batch, method, generator, beta) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        actor_out, log_prob = self.actor(method.actor_input(batch["obs"], batch, next_state=False), generator,
                                         deterministic=not cfg.actor_loss_noise, clip_noise=True)
        if log_prob is None:  # the deterministic output (TD3's loss): no entropy term
            log_prob = torch.zeros(len(actor_out), device=actor_out.device)
        q_all = self.q(batch["obs"], method.critic_action(actor_out, batch, next_state=False), frozen=True)
        q_pi = q_all.mean(0) if cfg.actor_q == "mean" else q_all.min(0).values
        actor_loss = method.actor_loss(self, batch, (beta * log_prob - q_pi).mean(), log_prob)
        self.actor_optim.zero_grad(set_to_none=True)
        actor_loss.backward()
        actor_grad = nn.utils.clip_grad_norm_(self.actor.parameters(), cfg.max_grad_norm, foreach=True)
        self.actor_optim.step()
        if self.actor_target is not None:
            with torch.no_grad():
                torch._foreach_lerp_(list(self.actor_target.parameters()), list(self.actor.parameters()), cfg.tau)

        if cfg.autotune and cfg.fixed_std is None:
            entropy_loss = -(self.log_entropy_coef * (log_prob.detach() + self.target_entropy)).mean()
            self.entropy_optim.zero_grad(set_to_none=True)
            entropy_loss.backward()
            self.entropy_optim.step()
        else:
            entropy_loss = torch.zeros((), device=log_prob.device)

        return {"actor_loss": actor_loss.detach(), "entropy_loss": entropy_loss.detach(),
                "log_prob": log_prob.detach().mean(), "actor_grad_norm": actor_grad.detach()}

    def sac_target(self, batch: dict[str, torch.Tensor], method, beta: torch.Tensor, generator: torch.Generator,
                   target_samples: int | None = None, entropy_backup: bool | None = None) -> torch.Tensor:
        """y = r + gamma (1 - terminated) (min_j Qbar_j(s', a') - beta log pi(a'|s')), j over all critics
        or a random ``target_subset`` of them, maxed over ``target_samples`` draws of a' (drawn from the
        target actor with ``actor_target``); one gamma per decision, so per chunk for chunked bases (as
        the official code). n-step rows carry their own ``discount`` (gamma^m) and reward sum."""
        k = self.cfg.target_samples if target_samples is None else target_samples
        entropy_backup = self.cfg.entropy_backup if entropy_backup is None else entropy_backup
        rows = batch if k == 1 else {key: value.repeat_interleave(k, 0) for key, value in batch.items()}
        actor = self.actor if self.actor_target is None else self.actor_target
        next_out, next_log_prob = actor(method.actor_input(rows["next_obs"], rows, next_state=True), generator,
                                        clip_noise=True)
        q_next = self.q(rows["next_obs"], method.critic_action(next_out, rows, next_state=True), target=True)
        subset = self.cfg.target_subset
        if subset is not None and subset < len(q_next):
            q_next = q_next[torch.randperm(len(q_next), generator=generator, device=generator.device)[:subset]]
        q_next = q_next.min(0).values
        if entropy_backup:
            q_next = q_next - beta * next_log_prob
        if k > 1:
            q_next = q_next.view(-1, k).max(1).values
        discount = batch["discount"] if "discount" in batch else self.cfg.gamma
        return batch["reward"] + discount * (1 - batch["terminated"]) * q_next

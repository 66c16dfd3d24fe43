"""``policy_decorator`` and ``residual_rl``: a residual SAC policy on a frozen base.

Executed action ``a = a_base + alpha * m * a_res`` with ``a_res`` a tanh-Gaussian in (-1, 1)
and ``m ~ Bernoulli(min(t / H, 1))`` per env per decision (the progressive exploration
schedule; t counts decisions summed over envs, as the official code). The buffer stores the
masked residual (0 where the base acted alone) and the base actions at s and s'. With a chunked
base the residual spans the executed chunk (methods_spec section 1).

The paper's component ablation is three switches: ``residual`` (off: the learned policy outputs
the whole action and replaces the base where m = 1), ``progressive`` (off: m = 1) and
``bounded`` (off: alpha = 1). ``residual_rl`` is the same with neither control.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import torch

from methods.method import EXPLORE, WARMUP, ActOut, ResidualMethod, register_method

ACTOR_INPUTS = ("obs", "obs+base_action")
CRITIC_INPUTS = ("sum", "concat", "res")

# (H, alpha) per task and base architecture: the paper's appendix table ``tab:hp`` (H in decisions).
PAPER_HPARAMS = {
    "maniskill/StackCube": {"bet": (1_000_000, 0.03)},
    "maniskill/PegInsertionSide": {"bet": (8_000_000, 0.3), "diffusion": (30_000, 0.1)},
    "maniskill/TurnFaucet": {"bet": (500_000, 0.2), "diffusion": (100_000, 0.1)},
    "maniskill/PushChair": {"bet": (4_000_000, 0.2), "diffusion": (300_000, 0.2)},
    "adroit/Door": {"bet": (100_000, 0.3)},
    "adroit/Pen": {"bet": (100_000, 0.3), "diffusion": (100_000, 0.2)},
    "adroit/Hammer": {"bet": (100_000, 0.3), "diffusion": (100_000, 0.1)},
    "adroit/Relocate": {"bet": (100_000, 0.2), "diffusion": (300_000, 0.1)},
}
GENERIC_HPARAMS = (100_000, 0.1)  # tasks the paper gives none for


def paper_hparams(task: str, arch: str | None, chunked: bool) -> tuple[int, float]:
    """(H, alpha) the paper uses for ``task`` with this base; a chunked base without its own
    entry takes Diffusion Policy's, any other BeT's (the paper's two base families)."""
    table = PAPER_HPARAMS.get(task, {})
    return table.get(arch) or table.get("diffusion" if chunked else "bet") or GENERIC_HPARAMS


ALPHA_GRID = (0.01, 0.03, 0.1, 0.3, 0.5)
H_GRID = (0, 30_000, 100_000, 300_000, 1_000_000)
ABLATIONS = {  # the paper's ablation families, as (variant suffix, overrides)
    "components": [(f"residual={int(r)}-progressive={int(p)}-bounded={int(b)}",
                    (f"method.residual={r}", f"method.progressive={p}", f"method.bounded={b}"))
                   for r, p, b in itertools.product([True, False], repeat=3)],
    "alpha": [(f"alpha={a}", (f"method.alpha={a}",)) for a in ALPHA_GRID],
    "H": [(f"H={h}", (f"method.H={h}",)) for h in H_GRID],
    "alpha_H": [(f"alpha={a}-H={h}", (f"method.alpha={a}", f"method.H={h}")) for a in ALPHA_GRID for h in H_GRID],
    "actor_input": [(f"actor_input={v}", (f"method.actor_input={v}",)) for v in ACTOR_INPUTS],
    "critic_input": [(f"critic_input={v}", (f"method.critic_input={v}",)) for v in CRITIC_INPUTS],
    # the reproduction study's hypotheses about the early collapse (results/collapse_study):
    # unchanged, a critic warm-up before the actor learns, the paper's entropy start (1.0) with the
    # official temperature lr and with one that lets it settle within a CPU-sized run, a penalty
    # on the residual's mean (constant, or fading with the schedule), a LayerNorm critic, a TD target
    # without the entropy term, both (RLPD's critic on sparse tasks), 3-step returns
    "collapse": [("", ()), ("critic_warmup=2500", ("sac.critic_warmup=2500",)),
                 ("entropy=1.0", ("sac.init_entropy_coef=1.0",)),
                 ("entropy=1.0-entropy_lr=0.003", ("sac.init_entropy_coef=1.0", "sac.entropy_lr=0.003")),
                 ("mean_penalty=10", ("method.mean_penalty=10",)),
                 ("mean_penalty=10-fade", ("method.mean_penalty=10", "method.mean_penalty_fade=True")),
                 ("critic_layer_norm", ("sac.critic_layer_norm=True",)),
                 ("entropy_backup=0", ("sac.entropy_backup=False",)),
                 ("critic_layer_norm-entropy_backup=0", ("sac.critic_layer_norm=True", "sac.entropy_backup=False")),
                 ("n_step=3", ("sac.n_step=3",))],
}


@dataclass
class DecoratorConfig:
    """Args:
    alpha: bound of the residual (None: the paper's value for this task and base).
    H: steps (decisions over all envs) until the residual is always used (None: the paper's).
    actor_input: ``obs`` or ``obs+base_action``.
    critic_input: the critic's action: ``sum`` (a_base + alpha a_res), ``concat`` ([a_res, a_base])
        or ``res`` (a_res).
    residual: learn a residual on the base (off: the learned policy acts instead of the base).
    progressive: the progressive exploration schedule (off: the residual is always used).
    bounded: scale the residual by alpha (off: alpha = 1).
    alpha_from_demos: with alpha None, set alpha to the mean over action dims of the demonstrations'
        per-dimension action std (from the base's checkpoint), the paper's rule of thumb ("close to the
        action scale observed in the demonstration dataset", section 5.3); off: the paper's table.
    mean_penalty: weight of the mean squared deterministic residual (tanh of the actor's mean) added
        to the actor loss (0: the paper). It keeps a rarely executed residual from drifting to its
        bound before the critic has seen what it does (results/collapse_study).
    mean_penalty_fade: scale the penalty by 1 - (the schedule's probability of executing the
        residual), so it holds the residual near zero while it is rarely executed and is gone once
        it always is (off: a constant weight). On Pen it only delays the collapse to when the weight
        reaches zero (results/collapse_study).
    """

    alpha: float | None = None
    H: int | None = None
    actor_input: str = "obs"
    critic_input: str = "sum"
    residual: bool = True
    progressive: bool = True
    bounded: bool = True
    alpha_from_demos: bool = False
    mean_penalty: float = 0.0
    mean_penalty_fade: bool = False

    def __post_init__(self):
        if self.alpha is not None and self.alpha <= 0:
            raise ValueError(f"alpha must be > 0, got {self.alpha}")
        if self.H is not None and self.H < 0:
            raise ValueError(f"H must be >= 0, got {self.H}")
        if self.mean_penalty < 0:
            raise ValueError(f"mean_penalty must be >= 0, got {self.mean_penalty}")
        if self.actor_input not in ACTOR_INPUTS:
            raise ValueError(f"actor_input must be one of {', '.join(ACTOR_INPUTS)}; got {self.actor_input!r}")
        if self.critic_input not in CRITIC_INPUTS:
            raise ValueError(f"critic_input must be one of {', '.join(CRITIC_INPUTS)}; got {self.critic_input!r}")


@register_method
class PolicyDecorator(ResidualMethod):
    name = "policy_decorator"
    image_obs = True
    Config = DecoratorConfig
    description = "residual SAC with bounded residuals and progressive exploration (Yuan et al. 2025)"
    ablations = ABLATIONS
    eval_metrics = ("residual_abs",)
    backbones = ("sac", "ppo")

    def __init__(self, cfg: DecoratorConfig, ctx):
        super().__init__(cfg, ctx)
        default_H, default_alpha = paper_hparams(ctx.spec.id, ctx.base_arch, self.chunk > 1)
        self.H = default_H if cfg.H is None else cfg.H
        if cfg.alpha is not None:
            alpha = cfg.alpha
        elif cfg.alpha_from_demos:
            alpha = float(self.base.norm.stats.act_std.mean())
        else:
            alpha = default_alpha
        self.alpha = alpha if cfg.bounded else 1.0
        self.eps = 0.0
        self.used_fraction = 0.0
        self._eval_abs: list[torch.Tensor] = []

    def resolved(self) -> dict:
        return {"alpha": self.alpha, "H": self.H}

    @property
    def actor_in_dim(self) -> int:
        return self.obs_dim + (self.actor_out_dim if self.cfg.actor_input == "obs+base_action" else 0)

    @property
    def critic_action_dim(self) -> int:
        return 2 * self.actor_out_dim if self.cfg.residual and self.cfg.critic_input == "concat" else self.actor_out_dim

    def schedule(self, step: int) -> float:
        if not self.cfg.progressive or self.H == 0:
            return 1.0
        return min(step / self.H, 1.0)

    def _actor_in(self, obs, base):
        return torch.cat([obs, base], -1) if self.cfg.actor_input == "obs+base_action" else obs

    def act(self, obs, mode, step):
        n = len(obs)
        base = self.base_chunk(obs)
        out = self.policy_output(obs, mode, self._actor_in(obs, base))
        if mode in (WARMUP, EXPLORE):
            self.eps = self.schedule(step)
            mask = (torch.rand(n, 1, generator=self.generator) < self.eps).float()
            self.used_fraction = float(mask.mean())
        else:
            mask = torch.ones(n, 1)
        if self.cfg.residual:
            stored = out * mask
            action = base + self.alpha * stored
        else:
            action = mask * self.alpha * out + (1 - mask) * base
            stored = action
        extras = {"base": base}
        if self.ctx.backbone == "ppo":  # which decisions executed a residual sample (PPO's policy loss)
            extras["used"] = mask[:, 0]
        return ActOut(action.view(n, self.chunk, self.act_dim), stored, extras)

    def extra_fields(self) -> dict[str, int]:
        return {**super().extra_fields(), **({"used": 0} if self.ctx.backbone == "ppo" else {})}

    def ppo_weight(self, rows):
        """A masked decision executed the base alone: no residual was sampled, so it carries no
        policy gradient (its value target still counts)."""
        return rows["used"] if self.cfg.residual else None

    def eval_act(self, obs, mode):
        base, out = self.eval_step(obs, mode)
        if out is None:
            return base
        return base + self.alpha * out if self.cfg.residual else self.alpha * out

    def eval_output(self, obs, base_chunk, mode):
        out = self.policy_output(obs, mode, self._actor_in(obs, base_chunk))
        self._eval_abs.append(out.abs().mean())
        return out

    def on_eval(self, result, step, evaluate):
        """Reports the mean |deterministic residual| (before alpha) seen in the evaluation."""
        value = float(torch.stack(self._eval_abs).mean()) if self._eval_abs else 0.0
        self._eval_abs = []
        return {"residual_abs": value}

    def actor_input(self, obs, batch, next_state):
        return self._actor_in(obs, batch["base_next" if next_state else "base"])

    def actor_loss(self, agent, batch, default, log_prob):
        weight = self.cfg.mean_penalty * ((1.0 - self.eps) if self.cfg.mean_penalty_fade else 1.0)
        if not weight:
            return default
        mean, _ = agent.actor(self.actor_input(batch["obs"], batch, next_state=False), deterministic=True)  # tanh'd
        return default + weight * mean.pow(2).mean()

    def critic_action(self, actor_out, batch, next_state):
        if not self.cfg.residual:
            return actor_out
        base = batch["base_next" if next_state else "base"]
        if self.cfg.critic_input == "sum":
            return base + self.alpha * actor_out
        if self.cfg.critic_input == "concat":
            return torch.cat([actor_out, base], -1)
        return actor_out

    def train_metrics(self):
        return {"epsilon": self.eps, "residual_used": self.used_fraction}


@dataclass
class ResidualConfig:
    """Args:
    actor_input / critic_input: as for policy_decorator.
    """

    actor_input: str = "obs"
    critic_input: str = "sum"

    def __post_init__(self):
        DecoratorConfig(actor_input=self.actor_input, critic_input=self.critic_input)  # same checks


@register_method
class ResidualRL(PolicyDecorator):
    name = "residual_rl"
    Config = ResidualConfig
    ablations = {k: ABLATIONS[k] for k in ("actor_input", "critic_input")}
    description = "residual SAC without bound or schedule (Johannink et al. 2019, Silver et al. 2018)"

    def __init__(self, cfg: ResidualConfig, ctx):
        super().__init__(DecoratorConfig(actor_input=cfg.actor_input, critic_input=cfg.critic_input,
                                         progressive=False, bounded=False), ctx)

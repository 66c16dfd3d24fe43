"""``resfit``: ResFiT (Ankile et al. 2025, arXiv 2509.19301), a per-step residual on a frozen base
learned off-policy with TD3-style deterministic actor updates against an ensemble critic.

Each env step the base gives its action (for a chunked base: the next action of its current chunk,
the base's own queue), the residual actor sees [observation, that base action] and the env executes
``clamp(a_base + r, -1, 1)``, ``r = action_scale * tanh(f(s, a_base))`` plus fixed-std Gaussian
exploration noise. The critic ensemble scores the executed action, ``Q(s, clamp(a_base + r))``, for
the data, the TD target and the actor loss alike (``critic_action``). Decisions are env steps
whatever the base's chunk, as in the official code (its ACT base acts in chunks, its residual per
step); on a chunk-1 base such as the Pen MLP, ResFiT is a residual TD3 with an ensemble critic.

Everything else is the shared engine's options, set in ``run_defaults`` (``bench config --method
resfit`` lists them): 10 critics, TD target from the min of 2 random ones and the target actor with
clipped noise (TD3's target smoothing), actor ascending the ensemble mean of the deterministic
residual, one actor update per 4 updates, n-step returns, a critic-only warm-up, demonstrations as
half of every batch (their base actions computed by the base at the demo states, the stored residual
the one that reproduces the demo's action), a warm-up of uniform residual noise on the base.

Defaults, traced to the official code (``amazon-science/residual-offpolicy-rl``, ``resfit/rl_finetuning``:
``config/residual_td3.py`` = R, ``config/rlpd.py`` = P, ``off_policy/rl/q_agent.py`` = Q,
``off_policy/rl/actor.py`` = A, ``scripts/train_residual_td3.py`` = T); the repository README's
launch line overrides some (noted "README"):

| setting | bench | official | |
|---|---|---|---|
| residual scale ``method.action_scale`` | 0.1 | R:97 ``action_scale=0.1`` (README 0.2) | follows R |
| exploration std ``sac.fixed_std`` | 0.05 | R:67-68 ``stddev_max/min=0.05`` (README 0.025) | follows R |
| target noise clip ``sac.noise_clip`` | 0.3 | P:102 ``stddev_clip`` | follows |
| n-step ``sac.n_step`` / gamma ``sac.gamma`` | 3 / 0.99 | P:165 / P:151 (README 5 / 0.995) | follows P |
| critics ``sac.num_critics`` / target min over ``sac.target_subset`` | 10 / 2 | P:48 ``num_q`` / P:58 ``min_q_heads`` | follows |
| actor objective ``sac.actor_q`` | mean | P:52 ``ensemble_mean`` | follows |
| actor loss on the deterministic residual ``sac.actor_loss_noise`` | False | Q:427-435 (``stddev=0.0``) | follows |
| target actor ``sac.actor_target``, Polyak ``sac.tau`` | on, 0.005 | Q:89, Q:318-324, Q:651; R:95 | follows |
| updates per step ``sac.utd`` / actor every ``sac.actor_every`` | 4 / 4 | P:154-155 (4 updates, 1 of them the actor's) | follows (see cadence) |
| critic warm-up ``sac.critic_warmup`` | 10,000 updates | R:49 | follows (see cadence) |
| learning starts ``sac.learning_starts`` | 10,000 steps | P:148 | follows |
| warm-up residual ``method.warmup_noise`` | U(-0.2, 0.2) on the base | R:56-62 | follows |
| lr actor / critic | 1e-6 / 1e-4 | R:93-94 | follows |
| batch / buffer | 256 / 200,000 | P:146-147 | follows |
| demos per batch ``method.offline_ratio`` | 0.5 | P:159, base actions by the base (R:19) | follows |
| grad-norm clip ``sac.max_grad_norm`` | 1.0 | P:115-116 | follows (per critic head, not the whole ensemble) |
| LayerNorm critic / actor | on / on | P:56 / P:93 | follows |
| last actor layer | zero | R:98 (``init_scale=0.0``), A:136-148 | follows |
| widths | ``sac.hidden`` (shared 3x256) | 2x1024 (P:40, P:69) | differs: states on a CPU, as the other baselines |
| optimiser | Adam | AdamW (Q:111-113, weight decay 0.01) | differs |
| critic loss | sum over heads of MSE | (mean over heads of abs TD error)^2 (Q:377-388) | differs |
| time-limit ends | bootstrapped | not (``done`` is terminated or truncated, T:954; ``utils/rb_transforms.py`` ``nonterminal``) | differs: bench's truncation rule |
| residual units | env actions in [-1, 1] | the dataset's range widened by (1 + action_scale) | differs |
| cadence | rounds of ``training_freq * utd`` updates; critic warm-up interleaved with collection | 4 updates after every env step (T:1027); the 10k critic updates at once, before any (T:925) | differs |
| observations | raw, as every bench network | standardised by the dataset (min std 0.1) | differs |
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import nn

from methods.method import EVAL_BASE, WARMUP, ActOut, BasePolicyMethod, register_method
from methods.offline import DemoOptions, OfflineMethod, demo_transitions, method_demos, summary
from methods.sac import _mlp, fixed_std_sample


@dataclass
class ResFiTConfig(DemoOptions):
    """Args:
    action_scale: bound of the residual's mean, tanh times this, in env action units (ResFiT: 0.1;
        its README's launch line: 0.2). Exploration noise (``sac.fixed_std``) comes on top.
    warmup_noise: before learning starts the residual is uniform in +-warmup_noise on the base
        (ResFiT's ``random_action_noise_scale`` with ``use_base_policy_for_warmup``: 0.2).
    offline_ratio: share of each update batch drawn from the demonstrations (ResFiT: 0.5; 0: no demos,
        its ablation).
    num_demos: demonstrations used (None: all of a file; generated demos: as many as base training uses).
    """

    action_scale: float = 0.1
    warmup_noise: float = 0.2
    offline_ratio: float = 0.5

    def __post_init__(self):
        super().__post_init__()
        if not 0 < self.action_scale <= 1 or not 0 <= self.warmup_noise <= 1:
            raise ValueError("action_scale must be in (0, 1] and warmup_noise in [0, 1]")
        if not 0 <= self.offline_ratio < 1:
            raise ValueError(f"offline_ratio must be in [0, 1), got {self.offline_ratio}")


class ResidualActor(nn.Module):
    """[obs, base action] -> LayerNorm MLP (orthogonal hidden layers, zero last layer) -> ``scale *
    tanh``: a residual in env action units, zero until it learns. Explores with N(0, std) noise, the
    noise clipped to +-noise_clip where asked (the TD target's), the sum clamped to [-1, 1] with a
    straight-through gradient (ResFiT's truncated normal). Its log-prob is 0: no entropy."""

    def __init__(self, in_dim: int, out_dim: int, hidden: tuple[int, ...], scale: float, std: float,
                 noise_clip: float):
        super().__init__()
        self.net = _mlp([in_dim, *hidden, out_dim], layer_norm=True)
        linears = [m for m in self.net if isinstance(m, nn.Linear)]
        for layer in linears[:-1]:
            nn.init.orthogonal_(layer.weight)
            nn.init.zeros_(layer.bias)
        nn.init.zeros_(linears[-1].weight)
        nn.init.zeros_(linears[-1].bias)
        self.scale, self.std, self.noise_clip = scale, std, noise_clip

    def forward(self, x: torch.Tensor, generator: torch.Generator | None = None, deterministic: bool = False,
                clip_noise: bool = False) -> tuple[torch.Tensor, torch.Tensor | None]:
        mean = self.scale * torch.tanh(self.net(x))
        if deterministic:
            return mean, None
        return fixed_std_sample(mean, self.std, self.noise_clip if clip_noise else None, generator)


@register_method
class ResFiT(OfflineMethod, BasePolicyMethod):
    name = "resfit"
    description = ("ResFiT: a per-step residual on the frozen base, TD3-style updates against a 10-critic "
                   "ensemble, n-step returns, demos in every batch (Ankile et al. 2025)")
    Config = ResFiTConfig
    eval_metrics = ("residual_abs",)
    run_defaults = (
        "sac.fixed_std=0.05", "sac.noise_clip=0.3", "sac.n_step=3", "sac.gamma=0.99",
        "sac.num_critics=10", "sac.target_subset=2", "sac.actor_q=mean", "sac.actor_loss_noise=False",
        "sac.actor_target=True", "sac.tau=0.005", "sac.utd=4", "sac.actor_every=4", "sac.critic_warmup=10000",
        "sac.learning_starts=10000", "sac.actor_lr=1e-6", "sac.critic_lr=1e-4", "sac.batch_size=256",
        "sac.buffer_size=200000", "sac.max_grad_norm=1.0", "sac.critic_layer_norm=True",
        "sac.entropy_backup=False", "sac.autotune=False",
    )

    def __init__(self, cfg: ResFiTConfig, ctx):
        self.base_chunk_len = ctx.chunk
        super().__init__(cfg, dataclasses.replace(ctx, chunk=1))  # one decision per env step
        self._next_base: torch.Tensor | None = None  # (N, A): the base's action at the current obs
        self._eval_abs: list[torch.Tensor] = []

    @property
    def actor_in_dim(self) -> int:
        return self.obs_dim + self.act_dim

    def extra_fields(self) -> dict[str, int]:
        return {"base": self.act_dim, "base_next": self.act_dim}

    def make_actor(self, sac_cfg):
        if sac_cfg.fixed_std is None:
            from tasks.errors import BenchError

            raise BenchError("resfit explores with fixed-std noise: keep sac.fixed_std set (its default 0.05)")
        return ResidualActor(self.actor_in_dim, self.act_dim, sac_cfg.hidden, self.cfg.action_scale,
                             sac_cfg.fixed_std, sac_cfg.noise_clip)

    # ---- acting -------------------------------------------------------------------------------
    def _base_now(self, obs: torch.Tensor) -> torch.Tensor:
        if self._next_base is None:
            self._next_base = self.base.act(obs).clone()
        return self._next_base

    def act(self, obs, mode, step):
        base = self._base_now(obs)
        if mode == WARMUP:
            res = (torch.rand(base.shape, generator=self.generator) * 2 - 1) * self.cfg.warmup_noise
        else:
            res = self.policy_output(obs, mode, torch.cat([obs, base], -1))
        action = (base + res).clamp(-1, 1)
        return ActOut(action[:, None], res, {"base": base})

    def after_decision(self, next_obs, final_obs, done) -> dict:
        """The base's action at s': at an episode's end what it would do at the final observation
        (its queued action, or a fresh chunk's first), else the action it takes next, computed once."""
        base_next = torch.empty(len(next_obs), self.act_dim)
        if done.any():
            base_next[done] = self.base.peek(final_obs)[done]
        self.base.reset(done)
        self._next_base = None
        base_next[~done] = self._base_now(next_obs)[~done]
        return {"base_next": base_next}

    def eval_act(self, obs, mode):
        base = self.eval_base.act(obs)
        if mode == EVAL_BASE:
            return base
        res = self.policy_output(obs, mode, torch.cat([obs, base], -1))
        self._eval_abs.append(res.abs().mean())
        return (base + res).clamp(-1, 1)

    def on_eval(self, result, step, evaluate):
        """The mean |deterministic residual| (env action units) seen in the evaluation."""
        value = float(torch.stack(self._eval_abs).mean()) if self._eval_abs else 0.0
        self._eval_abs = []
        return {"residual_abs": value}

    # ---- the critic's view --------------------------------------------------------------------
    def actor_input(self, obs, batch, next_state):
        return torch.cat([obs, batch["base_next" if next_state else "base"]], -1)

    def critic_action(self, actor_out, batch, next_state):
        return (batch["base_next" if next_state else "base"] + actor_out).clamp(-1, 1)

    # ---- demonstrations -----------------------------------------------------------------------
    def offline_transitions(self):
        """The demos' rows with the base's actions at their states (a fresh base, its own seed, run
        along each demo as it would act online) and, as the stored residual, demo action minus base
        action, so that the critic sees the demo's action."""
        episodes = demo_transitions(method_demos(self), self.spec)
        self.demo_summary = summary(episodes)
        # each episode's states, then its last next state: the base acts along them in lockstep
        paths = [torch.cat([e["obs"], e["next_obs"][-1:]]) for e in episodes]
        lengths = torch.tensor([len(p) for p in paths])
        base = self.ctx.make_base(len(paths), self.ctx.seed + 15485863)
        acted = torch.zeros(len(paths), int(lengths.max()), self.act_dim)
        for t in range(int(lengths.max())):
            active = t < lengths
            obs = torch.stack([p[min(t, len(p) - 1)] for p in paths])
            acted[:, t] = base.act(obs, active)
        rows = []
        for i, e in enumerate(episodes):
            steps = len(e["obs"])
            b = acted[i, :steps + 1]
            rows.append({**e, "actor_out": e["actor_out"] - b[:steps], "base": b[:steps], "base_next": b[1:]})
        return rows

    # ---- bookkeeping --------------------------------------------------------------------------
    def resolved(self) -> dict:
        return {"action_scale": self.cfg.action_scale, "decision": "env step",
                "base_chunk": self.base_chunk_len, "offline_ratio": self.cfg.offline_ratio,
                "demos": self.demo_summary}

    def state_dict(self) -> dict:
        return {**super().state_dict(), "next_base": self._next_base}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self._next_base = state["next_base"]


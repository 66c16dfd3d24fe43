"""A residual method written from ``ResidualMethod`` alone (README, "Adding a method"): the
residual is added only where the base is unsure, measured by how much the base's action changes
from one decision to the next (a cheap proxy for a jittery base; not a published method).

a = a_base + scale * g * a_res,  g = 1 if |a_base(s) - a_base(s_prev)|_inf > threshold else 0
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from methods.method import WARMUP, ActOut, ResidualMethod, register_method


@dataclass
class GatedConfig:
    """Args:
    scale: bound of the residual (as Policy Decorator's alpha).
    threshold: base-action change (max over dims) above which the residual is executed.
    """

    scale: float = 0.1
    threshold: float = 0.05

    def __post_init__(self):
        if self.scale <= 0 or self.threshold < 0:
            raise ValueError("scale must be > 0 and threshold >= 0")


@register_method
class GatedResidual(ResidualMethod):
    name = "gated_residual"
    description = "a residual executed only where the base's action jumps (an interface example)"
    Config = GatedConfig

    def __init__(self, cfg: GatedConfig, ctx):
        super().__init__(cfg, ctx)
        self._last_base = torch.zeros(ctx.num_envs, self.chunk * self.act_dim)
        self.gated_fraction = 0.0

    def act(self, obs, mode, step):
        base = self.base_chunk(obs)  # (N, chunk * act_dim), computed once per decision and cached
        out = self.policy_output(obs, mode)  # uniform in WARMUP, sampled in EXPLORE: in [-1, 1]
        gate = ((base - self._last_base).abs().amax(1, keepdim=True) > self.cfg.threshold).float()
        if mode == WARMUP:
            gate = torch.ones_like(gate)  # random residuals everywhere before learning starts
        self._last_base, self.gated_fraction = base.clone(), float(gate.mean())
        stored = out * gate  # what the critic sees is what was executed
        action = base + self.cfg.scale * stored
        return ActOut(action.view(len(obs), self.chunk, self.act_dim), stored, {"base": base})

    def eval_act(self, obs, mode):
        base, out = self.eval_step(obs, mode)  # (N, A) base action; this step's actor output or None
        return base if out is None else base + self.cfg.scale * out

    def critic_action(self, actor_out, batch, next_state):
        return batch["base_next" if next_state else "base"] + self.cfg.scale * actor_out

    def train_metrics(self):
        return {"gated_fraction": self.gated_fraction}

    def state_dict(self):
        return {**super().state_dict(), "last_base": self._last_base}

    def load_state_dict(self, state):
        super().load_state_dict(state)
        self._last_base = state["last_base"]

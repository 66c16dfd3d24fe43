"""``sac_finetune``: the base policy itself as SAC's actor, fine-tuned online (the paper's "RL
fine-tuning" baseline; methods_spec section 5).

The actor's mean is the base network's action on its own observation window: tanh(mu) = the
base action (mu = atanh of it, clipped to +-0.999), so the fine-tuned policy starts as the base;
a learned state-independent log-std (from ``init_log_std``) samples around it as a squashed
Gaussian. With ``lora_rank`` > 0 only LoRA adapters on the network's linear layers (B = 0 at
init, so the output is unchanged) and the log-std learn, the base weights frozen; 0 fine-tunes
every weight. BeT keeps its argmax bin, so gradients reach its offsets and the layers below, not
the bin choice. The network acts deterministically (dropout off) inside the actor. The critic
sees the raw observation and the action; the actor reads the window, stored at s and s' when
collected. The paper advises a critic warm-up before the actor moves (``run_defaults``:
``sac.critic_warmup=2000`` updates). Bases that act in chunks (Diffusion Policy) are refused.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from methods.base.frozen import Normalizer
from methods.method import EVAL_BASE, ActOut, BasePolicyMethod, register_method
from methods.sac import squashed_sample
from tasks.errors import BenchError


class LoRALinear(nn.Module):
    """y = W x + b + (alpha / r) B A x with W, b frozen, B = 0 at init (Hu et al. 2021)."""

    def __init__(self, base: nn.Linear, rank: int, alpha: float):
        super().__init__()
        self.base = base.requires_grad_(False)
        self.down = nn.Parameter(torch.empty(rank, base.in_features))
        self.up = nn.Parameter(torch.zeros(base.out_features, rank))
        nn.init.kaiming_uniform_(self.down, a=math.sqrt(5))
        self.scale = alpha / rank

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.base(x) + self.scale * F.linear(F.linear(x, self.down), self.up)


def add_lora(module: nn.Module, rank: int, alpha: float) -> int:
    """Wrap every nn.Linear that ``module`` calls as a module; returns how many. Attention
    projections are left alone: ``nn.MultiheadAttention`` reads their weights directly."""
    count = 0
    for name, child in module.named_children():
        if isinstance(child, nn.MultiheadAttention):
            continue
        if type(child) is nn.Linear:
            setattr(module, name, LoRALinear(child, rank, alpha))
            count += 1
        else:
            count += add_lora(child, rank, alpha)
    return count


class BaseActor(nn.Module):
    """The base network as a squashed-Gaussian actor over flattened observation windows."""

    def __init__(self, model, normalizer: Normalizer, history: int, lora_rank: int, lora_alpha: float,
                 init_log_std: float, log_std_range: tuple[float, float]):
        super().__init__()
        self.model = copy.deepcopy(model)
        self.model.requires_grad_(lora_rank == 0)
        self.adapters = add_lora(self.model, lora_rank, lora_alpha) if lora_rank else 0
        self.train()
        self.register_buffer("act_center", normalizer.act_center.clone().float())
        self.register_buffer("act_half_range", normalizer.act_half_range.clone().float())
        self.history, self.obs_dim = history, model.obs_dim
        self.log_std = nn.Parameter(torch.full((model.act_dim,), float(init_log_std)))
        self.log_std_min, self.log_std_max = log_std_range

    def train(self, mode: bool = True):
        super().train(mode)
        self.model.eval()  # deterministic inside the actor: SAC's noise explores
        for layer in self.model.modules():
            if isinstance(layer, nn.TransformerEncoderLayer):
                # its eval-mode fast path reads linear1/linear2's weights directly, past the
                # adapters; the flag alone turns it off (its dropouts are children, still in eval)
                layer.training = True
        return self

    def forward(self, x: torch.Tensor, generator: torch.Generator | None = None, deterministic: bool = False,
                clip_noise: bool = False) -> tuple[torch.Tensor, torch.Tensor | None]:
        window = x.view(len(x), self.history, self.obs_dim)
        action = self.model.predict(window)[:, 0] * self.act_half_range + self.act_center
        mean = torch.atanh(action.clamp(-0.999, 0.999))
        if deterministic:
            return torch.tanh(mean), None
        return squashed_sample(mean, self.log_std.clamp(self.log_std_min, self.log_std_max).expand_as(mean),
                               generator)


@dataclass
class FinetuneOptions:
    """Args:
    lora_rank: LoRA rank of the adapters (0: fine-tune every weight of the base network).
    lora_alpha: LoRA scale numerator (the update is alpha / rank * B A x).
    init_log_std: starting log-std of the exploration noise, in pre-tanh action units (-5: std
        0.007, below what the fragile Door bases tolerate).
    """

    lora_rank: int = 8
    lora_alpha: float = 16.0
    init_log_std: float = -5.0

    def __post_init__(self):
        if self.lora_rank < 0 or self.lora_alpha <= 0:
            raise ValueError("lora_rank must be >= 0 and lora_alpha > 0")


@register_method
class SACFinetune(BasePolicyMethod):
    name = "sac_finetune"
    description = "the base network itself as SAC's actor (LoRA adapters), fine-tuned online"
    Config = FinetuneOptions
    run_defaults = ("sac.critic_warmup=2000",)
    random_warmup = False  # the base explores from the first decision

    def __init__(self, cfg: FinetuneOptions, ctx):
        super().__init__(cfg, ctx)
        if self.chunk != 1:
            raise BenchError(f"sac_finetune needs a base acting one step at a time; {ctx.base_arch} acts in "
                             f"chunks of {self.chunk}")
        self.history = self.base.history_len

    @property
    def actor_in_dim(self) -> int:
        return self.history * self.obs_dim

    def extra_fields(self) -> dict[str, int]:
        return {"window": self.actor_in_dim, "window_next": self.actor_in_dim}

    def make_actor(self, sac_cfg):
        return BaseActor(self.base.model, self.base.norm, self.history, self.cfg.lora_rank, self.cfg.lora_alpha,
                         self.cfg.init_log_std, (sac_cfg.log_std_min, sac_cfg.log_std_max))

    def act(self, obs, mode, step):
        self.base.act(obs)  # advances the window
        window = self.base.window().flatten(1)
        out = self.policy_output(obs, mode, actor_in=window)
        return ActOut(out.view(len(obs), 1, self.act_dim), out, {"window": window})

    def after_decision(self, next_obs, final_obs, done):
        window_next = self.base.peek_window(final_obs).flatten(1)
        self.base.reset(done)
        return {"window_next": window_next}

    def actor_input(self, obs, batch, next_state):
        return batch["window_next" if next_state else "window"]

    def eval_act(self, obs, mode):
        base = self.eval_base.act(obs)
        if mode == EVAL_BASE:
            return base
        return self.policy_output(obs, mode, actor_in=self.eval_base.window().flatten(1))

    def train_metrics(self) -> dict[str, float]:
        return {"actor_log_std": float(self.agent.actor.log_std.detach().mean())}

    def resolved(self) -> dict:
        actor = self.agent.actor
        return {"lora_rank": self.cfg.lora_rank, "adapters": actor.adapters,
                "trainable_parameters": sum(p.numel() for p in actor.parameters() if p.requires_grad)}

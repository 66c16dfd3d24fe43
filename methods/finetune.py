"""The base network as SAC's actor: what the fine-tuning baselines share (``sac_finetune``,
``rlpd``, ``calql``, ``rot``; methods_spec section 5 and the paper's ``appendix:ft_base_policy``).

``BaseActor`` wraps a copy of the base model. Its mean is the base's own regression output, so
the untrained actor acts exactly as the base: with the paper's "modified" base (``bench
train-base --set model.tanh_head=True --set model.action_scale=0.5``, ``tab:bet_modified``) the
actor samples u ~ N(pre, std) around the head's pre-tanh output and acts ``shift + tanh(u)``
(BeT: ``shift`` is the chosen bin's centre, a constant with unit Jacobian, so the log-prob is
the squashed Gaussian's on the offset); a plain head's action x is read back as a shift x - c
plus tanh(atanh(c)), c = x clamped to +-0.999, so it samples around x, every dimension keeps a
unit gradient, and the deterministic actor is the base's own output (no clamp: a plain base acts
past +-1 of its normalised units, inside the env's bounds). Actions live in the model's scaled,
normalised units (what the critic sees); ``env_action`` maps them to the env. A fixed std
(``sac.fixed_std``, ROT) and its clip are in env-action units, as ROT's config. A base acting
with dropout (``base_rollout=dropout``) is refused: the actor's noise must be its only randomness.

What learns (``add_adapters``): LoRA adapters (B = 0 at init, so the output is unchanged) and
the actor's log-std; the base weights stay frozen. Where the adapters go follows the paper for
BeT (all attention layers and the final regression head); other bases have no attention:
- BeT: every ``nn.MultiheadAttention`` (its fused q/k/v projection and its output projection)
  by ``AttentionLoRA``, and the offset outputs of the regression head by ``OffsetLoRA``. Both are
  written here because peft cannot do them as needed: its attention adapter merges the adapter
  into the frozen weights before each forward and subtracts it after, so the "frozen" base
  drifts by float rounding (measured: 3e-7 after 150 updates); and bench's BeT head is one
  ``nn.Linear`` for bin logits and offsets, which peft adapts only as a whole (the bin choice
  must stay the base's, as in the paper);
- MLP and CNN: every ``nn.Linear`` and ``nn.Conv1d`` through peft (the last is the regression head);
- RNN: its regression head through peft (peft has no LSTM adapter), the LSTM frozen;
- Diffusion Policy (DIPO, the paper's "LoRA to all layers"): every ``nn.Linear`` and
  ``nn.Conv1d`` of the U-Net through peft, and its ``nn.ConvTranspose1d`` upsamplers by
  ``ConvTransposeLoRA`` (peft has no adapter for them); GroupNorm stays frozen.
``lora_rank=0`` fine-tunes every weight instead.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from methods.method import EVAL_BASE, ActOut, BasePolicyMethod
from methods.sac import squashed_sample
from tasks.errors import BenchError

ACTORS = ("base", "fresh")


class OffsetLoRA(nn.Module):
    """LoRA on the offset rows of BeT's head (outputs ``skip:``): y = W x + b, plus
    (alpha / r) B A x on y[..., skip:] only, W and b frozen, B = 0 at init."""

    def __init__(self, head: nn.Linear, skip: int, rank: int, alpha: float):
        super().__init__()
        self.base, self.skip = head.requires_grad_(False), skip
        self.lora_A = nn.Parameter(torch.empty(rank, head.in_features))
        self.lora_B = nn.Parameter(torch.zeros(head.out_features - skip, rank))
        nn.init.kaiming_uniform_(self.lora_A, a=math.sqrt(5))  # peft's default init
        self.scale = alpha / rank

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.base(x)
        delta = self.scale * F.linear(F.linear(x, self.lora_A), self.lora_B)
        return torch.cat([out[..., :self.skip], out[..., self.skip:] + delta], -1)


class AttentionLoRA(nn.Module):
    """LoRA on a frozen ``nn.MultiheadAttention``'s fused q/k/v projection and output projection:
    the attention runs on W + (alpha / r) B A, computed out of place (the frozen weights are
    never written), B = 0 at init. Called as the module it wraps."""

    def __init__(self, attention: nn.MultiheadAttention, rank: int, alpha: float):
        super().__init__()
        if not attention._qkv_same_embed_dim:
            raise BenchError("LoRA on attention needs one fused q/k/v projection")
        self.base = attention.requires_grad_(False)
        width = attention.embed_dim
        self.lora_A = nn.Parameter(torch.empty(rank, width))
        self.lora_B = nn.Parameter(torch.zeros(3 * width, rank))
        self.out_lora_A = nn.Parameter(torch.empty(rank, width))
        self.out_lora_B = nn.Parameter(torch.zeros(width, rank))
        for down in (self.lora_A, self.out_lora_A):
            nn.init.kaiming_uniform_(down, a=math.sqrt(5))  # peft's default init
        self.scale = alpha / rank
        # what nn.TransformerEncoderLayer reads off its attention
        self.batch_first, self._qkv_same_embed_dim = attention.batch_first, True

    def forward(self, query, key, value, key_padding_mask=None, need_weights=True, attn_mask=None,
                average_attn_weights=True, is_causal=False):
        a = self.base
        if a.batch_first:
            query, key, value = (x.transpose(0, 1) for x in (query, key, value))
        out, weights = F.multi_head_attention_forward(
            query, key, value, a.embed_dim, a.num_heads, a.in_proj_weight + self.scale * self.lora_B @ self.lora_A,
            a.in_proj_bias, a.bias_k, a.bias_v, a.add_zero_attn, a.dropout,
            a.out_proj.weight + self.scale * self.out_lora_B @ self.out_lora_A, a.out_proj.bias,
            training=a.training, key_padding_mask=key_padding_mask, need_weights=need_weights, attn_mask=attn_mask,
            average_attn_weights=average_attn_weights, is_causal=is_causal)
        return (out.transpose(0, 1) if a.batch_first else out), weights


class ConvTransposeLoRA(nn.Module):
    """LoRA on a frozen ``nn.ConvTranspose1d`` (peft has no transposed-conv adapter): the conv
    runs on W + (alpha / r) (B A) reshaped to W's (in, out, kernel) shape, out of place, B = 0 at
    init. Diffusion Policy's U-Net upsamples with it."""

    def __init__(self, conv: nn.ConvTranspose1d, rank: int, alpha: float):
        super().__init__()
        self.base = conv.requires_grad_(False)
        cin, cout, kernel = conv.weight.shape
        self.lora_A = nn.Parameter(torch.empty(rank, cout * kernel))
        self.lora_B = nn.Parameter(torch.zeros(cin, rank))
        nn.init.kaiming_uniform_(self.lora_A, a=math.sqrt(5))  # peft's default init
        self.scale = alpha / rank

    def delta_weight(self) -> torch.Tensor:
        return self.scale * (self.lora_B @ self.lora_A).view_as(self.base.weight)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        c = self.base
        weight = c.weight + self.delta_weight()
        return F.conv_transpose1d(x, weight, c.bias, c.stride, c.padding, c.output_padding, c.groups, c.dilation)


class MergedCopy:
    """A plain copy of an adapted model whose weights ``refresh`` sets to W + the adapters' delta
    (LoRA's merge, done out of place, the adapted model untouched): a no-gradient pass then runs
    one layer where the adapters run three (DIPO's target sampling, ~30% faster per pass).

    Args:
        adapted: the model with adapters (``add_adapters``'s peft layers and ``ConvTransposeLoRA``).
        plain: a copy of the same model without adapters (its other weights are the frozen ones)."""

    def __init__(self, adapted: nn.Module, plain: nn.Module):
        from peft.tuners.lora import LoraLayer

        self.model = plain.requires_grad_(False)
        self.pairs = [(plain.get_submodule(name).weight, module) for name, module in adapted.named_modules()
                      if isinstance(module, (LoraLayer, ConvTransposeLoRA))]
        if any(isinstance(m, (AttentionLoRA, OffsetLoRA)) for m in adapted.modules()):
            raise BenchError("MergedCopy merges peft layers and ConvTransposeLoRA only")

    @torch.no_grad()
    def refresh(self) -> nn.Module:
        for weight, module in self.pairs:
            if isinstance(module, ConvTransposeLoRA):
                weight.copy_(module.base.weight + module.delta_weight())
            else:
                weight.copy_(module.get_base_layer().weight + module.get_delta_weight("default"))
        return self.model


def peft_targets(model: nn.Module) -> list[str]:
    """Names of the modules peft adapts in ``model`` (see the module docstring)."""
    arch = model.arch_name
    if arch == "bet":
        return []
    if arch == "rnn":
        return ["head"]
    if arch in ("mlp", "cnn", "diffusion"):
        return [n for n, m in model.named_modules() if isinstance(m, (nn.Linear, nn.Conv1d))]
    raise BenchError(f"no LoRA targets on a {arch} base (mlp, rnn, cnn, bet, diffusion have them)")


def add_adapters(model: nn.Module, rank: int, alpha: float) -> list[str]:
    """Freeze ``model`` and add LoRA adapters where the module docstring says; returns their names."""
    model.requires_grad_(False)
    targets = peft_targets(model)
    if targets:
        from peft import LoraConfig, inject_adapter_in_model  # here: peft loads transformers (~5 s)

        inject_adapter_in_model(LoraConfig(r=rank, lora_alpha=alpha, target_modules=targets), model)
    if model.arch_name == "bet":
        for name, layer in model.named_modules():
            if isinstance(layer, nn.TransformerEncoderLayer):
                layer.self_attn = AttentionLoRA(layer.self_attn, rank, alpha)
                targets.append(f"{name}.self_attn")
        model.head = OffsetLoRA(model.head, model.config.clusters, rank, alpha)
        targets.append("head (offset outputs)")
    for name, parent in list(model.named_modules()):
        for child_name, child in list(parent.named_children()):
            if isinstance(child, nn.ConvTranspose1d):
                setattr(parent, child_name, ConvTransposeLoRA(child, rank, alpha))
                targets.append(f"{name}.{child_name}")
    return targets


class BaseActor(nn.Module):
    """The base network as SAC's actor over flattened observation windows; called like the
    engine's actors, ``actor(x, generator, deterministic, clip_noise) -> (action, log_prob)``.
    With ``fixed_std`` (ROT) it explores DrQ-v2's way: the mean plus clipped Gaussian noise, std
    and clip in env-action units (ROT's 0.1 and 0.3 act on the env's [-1, 1] actions)."""

    def __init__(self, model, normalizer, history: int, lora_rank: int, lora_alpha: float, init_log_std: float,
                 log_std_range: tuple[float, float], fixed_std: float | None = None, noise_clip: float = 0.3):
        super().__init__()
        self.model = copy.deepcopy(model)
        self.model.requires_grad_(True)
        self.adapters = add_adapters(self.model, lora_rank, lora_alpha) if lora_rank else ["every weight"]
        self.train()
        self.register_buffer("act_center", normalizer.act_center.clone().float())
        self.register_buffer("act_half_range", normalizer.act_half_range.clone().float())
        # one env-action unit in the actor's units, per dimension (the inverse of ``env_action``'s slope)
        self.register_buffer("env_unit", model.action_scale / self.act_half_range)
        self.history, self.obs_dim, self.act_dim = history, model.obs_dim, model.act_dim
        self.fixed_std, self.noise_clip = fixed_std, noise_clip
        self.log_std = nn.Parameter(torch.full((model.act_dim,), float(init_log_std))) if fixed_std is None else None
        self.log_std_min, self.log_std_max = log_std_range

    def train(self, mode: bool = True):
        super().train(mode)
        self.model.eval()  # deterministic inside the actor: SAC's noise explores
        for layer in self.model.modules():
            if isinstance(layer, nn.TransformerEncoderLayer):
                # its eval-mode fast path reads the attention and linear weights directly, past the
                # adapters; the flag alone turns it off (its dropouts are children, still in eval)
                layer.training = True
        return self

    def parts(self, window: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(shift, pre) with the base's action ``shift + tanh(pre)`` in the model's scaled units."""
        shift, pre = self.model.regression_parts(window)
        if self.model.tanh_head:
            return shift, pre
        # a plain head: the part of x past +-0.999 is a shift (atanh of it would move the action)
        action = shift + pre
        inside = action.clamp(-0.999, 0.999)
        return action - inside, torch.atanh(inside)

    def forward(self, x: torch.Tensor, generator: torch.Generator | None = None, deterministic: bool = False,
                clip_noise: bool = False) -> tuple[torch.Tensor, torch.Tensor | None]:
        window = x.view(len(x), self.history, self.obs_dim)
        if deterministic:  # the base's own action, bit for bit on either head
            shift, pre = self.model.regression_parts(window)
            return shift + self.model.squash(pre), None
        shift, pre = self.parts(window)
        if self.fixed_std is None:
            log_std = self.log_std.clamp(self.log_std_min, self.log_std_max).expand_as(pre)
            action, log_prob = squashed_sample(pre, log_std, generator)
            return shift + action, log_prob
        noise = torch.randn(pre.shape, generator=generator, device=pre.device) * (self.fixed_std * self.env_unit)
        if clip_noise:
            clip = self.noise_clip * self.env_unit
            noise = torch.maximum(torch.minimum(noise, clip), -clip)
        action = torch.tanh(pre) + noise
        action = action - action.detach() + action.detach().clamp(-1, 1)  # straight-through, as FixedStdActor
        return shift + action, torch.zeros(len(x), device=x.device)

    def log_prob(self, x: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """log pi(action | x) of the squashed Gaussian (PPO's ratio; not for ``fixed_std``)."""
        from methods.ppo import squashed_log_prob

        shift, pre = self.parts(x.view(len(x), self.history, self.obs_dim))
        log_std = self.log_std.clamp(self.log_std_min, self.log_std_max).expand_as(pre)
        return squashed_log_prob(pre, log_std, action - shift)

    def env_action(self, out: torch.Tensor) -> torch.Tensor:
        """The actor's output (scaled, normalised units) as env actions in [-1, 1]."""
        return (self.model.unscaled(out) * self.act_half_range + self.act_center).clamp(-1, 1)

    def env_delta(self, delta: torch.Tensor) -> torch.Tensor:
        """A difference of actor outputs in env-action units (no clamp)."""
        return delta / self.env_unit

    def actor_units(self, env_action: torch.Tensor) -> torch.Tensor:
        """Env actions (demos) in the actor's output units (the inverse of ``env_action``)."""
        return self.model.scaled((env_action - self.act_center) / self.act_half_range)


@dataclass
class FinetuneOptions:
    """Args:
    actor: ``base``: the base network is the actor (the paper's fine-tuning baselines);
        ``fresh``: a new 3x256 MLP actor on the raw observation (the original RLPD / Cal-QL / ROT).
    lora_rank: LoRA rank of the adapters (0: fine-tune every weight of the base network).
    lora_alpha: LoRA scale numerator (the update is alpha / rank * B A x).
    init_log_std: starting log-std of the exploration noise, in pre-tanh action units, with
        either backbone (``ppo_finetune`` too; ``ppo.init_log_std`` is the residual actors').
        -5 (std 0.007) because this noise lands on the base's own action: on the modified base
        (x0.5) -1 is std ~0.7 in env units (Pen, 20 episodes: the exploring actor succeeds 0.25
        at -1, 0.65 at -5, its mean 0.70), while Policy Decorator's and Residual RL's -1
        (``ppo.init_log_std``) is on a residual that starts at zero, scaled by alpha in PD.
    """

    actor: str = "base"
    lora_rank: int = 8
    lora_alpha: float = 16.0
    init_log_std: float = -5.0

    def __post_init__(self):
        if self.actor not in ACTORS:
            raise ValueError(f"actor must be one of {', '.join(ACTORS)}, got {self.actor!r}")
        if self.lora_rank < 0 or self.lora_alpha <= 0:
            raise ValueError("lora_rank must be >= 0 and lora_alpha > 0")


class BaseActorMethod(BasePolicyMethod):
    """A method whose SAC actor is the base network (``BaseActor``), or with ``actor=fresh`` the
    engine's MLP actor on the raw observation. The actor's input is stored as ``window`` at s
    and ``window_next`` at s' (the base's normalised observation window, or the observation)."""

    random_warmup = False  # the actor explores from the first decision

    @classmethod
    def refuses_base(cls, arch: str) -> str | None:
        from methods.base.models import BaseModel, get_arch

        if get_arch(arch)[0].regression_parts is BaseModel.regression_parts:
            return (f"{cls.name} fine-tunes a base with a regression head acting one step at a time (mlp, rnn, cnn, "
                    f"bet); {arch} acts in chunks (DIPO fine-tunes Diffusion Policy)")
        return None

    @classmethod
    def refuses_rollout(cls, cfg, mode: str) -> str | None:
        if mode == "dropout" and cfg.actor != "fresh":
            # dropout masks are randomness the actor's log-prob does not know (SAC's entropy, PPO's
            # ratio), and an actor without them is not the base the step-0 row evaluates
            return (f"{cls.name} fine-tunes the base as its actor, whose noise must be its only randomness: "
                    f"this base acts with dropout (base_rollout=dropout or its checkpoint's mode); run it "
                    f"with --set base_rollout=eval")
        return None

    def __init__(self, cfg, ctx):
        super().__init__(cfg, ctx)
        self.fresh = cfg.actor == "fresh"
        if self.chunk != 1 and not self.fresh:
            raise BenchError(f"{self.name} fine-tunes a base acting one step at a time; {ctx.base_arch} acts in "
                             f"chunks of {self.chunk} (DIPO fine-tunes Diffusion Policy)")
        self.history = 1 if self.fresh else self.base.history_len
        why = self.refuses_rollout(cfg, getattr(self.base, "rollout_mode", "eval"))
        if why:
            raise BenchError(why)

    @property
    def base_at_step0(self) -> bool:
        """Step 0 is the base alone unless an offline phase changes the actor first."""
        return not self.fresh and self.pretrain_updates == 0

    @property
    def actor_in_dim(self) -> int:
        return self.history * self.obs_dim

    def extra_fields(self) -> dict[str, int]:
        return {"window": self.actor_in_dim, "window_next": self.actor_in_dim}

    def make_actor(self, sac_cfg):
        if self.fresh:
            return None
        return BaseActor(self.base.model, self.base.norm, self.history, self.cfg.lora_rank, self.cfg.lora_alpha,
                         self.cfg.init_log_std, (sac_cfg.log_std_min, sac_cfg.log_std_max), sac_cfg.fixed_std,
                         sac_cfg.noise_clip)

    def env_action(self, out: torch.Tensor) -> torch.Tensor:
        return out if self.fresh else self.agent.actor.env_action(out)

    def _window(self, policy, obs: torch.Tensor) -> torch.Tensor:
        if self.fresh:
            return obs
        policy.push(obs)
        return policy.window().flatten(1)

    def act(self, obs, mode, step):
        window = self._window(self.base, obs)
        out = self.policy_output(obs, mode, actor_in=window)
        return ActOut(self.env_action(out).view(len(obs), 1, self.act_dim), out, {"window": window})

    def after_decision(self, next_obs, final_obs, done):
        window_next = final_obs if self.fresh else self.base.peek_window(final_obs).flatten(1)
        self.base.reset(done)
        return {"window_next": window_next}

    def actor_input(self, obs, batch, next_state):
        return batch["window_next" if next_state else "window"]

    def eval_act(self, obs, mode):
        if mode == EVAL_BASE:
            return self.eval_base.act(obs)
        return self.env_action(self.policy_output(obs, mode, actor_in=self._window(self.eval_base, obs)))

    def demo_rows(self, episode: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """One demo's offline rows with the actor's input at s and s' and the action in the
        actor's units (``methods.offline.demo_transitions`` gives obs, next_obs, env actions)."""
        if self.fresh:
            return {**episode, "window": episode["obs"], "window_next": episode["next_obs"]}
        frames = self.base.norm.obs(torch.cat([episode["obs"], episode["next_obs"][-1:]]))
        windows = demo_windows(frames, self.history).flatten(1)
        return {**episode, "window": windows[:-1], "window_next": windows[1:],
                "actor_out": self.agent.actor.actor_units(episode["actor_out"])}

    def train_metrics(self) -> dict[str, float]:
        log_std = getattr(self.agent.actor, "log_std", None)
        return {} if not isinstance(log_std, nn.Parameter) else {"actor_log_std": float(log_std.detach().mean())}

    def resolved(self) -> dict:
        actor = self.agent.actor
        out = {"actor": self.cfg.actor,
               "trainable_parameters": sum(p.numel() for p in actor.parameters() if p.requires_grad)}
        if not self.fresh:
            out.update(lora_rank=self.cfg.lora_rank, adapters=actor.adapters, tanh_head=actor.model.tanh_head,
                       action_scale=actor.model.action_scale)
        return out


def demo_windows(frames: torch.Tensor, history: int) -> torch.Tensor:
    """(T, history, D): each frame's window of the last ``history`` frames, padded at the start by
    repeating the first (as ``FrozenPolicy`` and base training pad)."""
    index = np.clip(np.arange(len(frames))[:, None] + np.arange(-history + 1, 1)[None], 0, None)
    return frames[torch.from_numpy(index)]

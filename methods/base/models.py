"""Base-policy architectures and their registry.

Every architecture is an ``nn.Module`` working in normalised space with one contract:
- ``window``: which observations and actions a training sample holds, relative to the step t
  whose action is predicted (``WindowSpec``);
- ``loss(obs, actions)``: the imitation loss on a batch of such windows;
- ``predict(obs, generator)``: an action chunk ``(B, act_horizon, A)`` from an observation
  history ``(B, obs_horizon, D)``; ``act_horizon`` is 1 for single-step policies.
- ``prepare(actions)``: a one-off fit on the dataset's normalised actions (BeT's k-means).

Regression bases (MLP, RNN, CNN, BeT) also expose what the fine-tuning baselines need
(``methods.finetune``): ``regression_parts(obs) -> (shift, pre)`` with the action, in the
model's scaled units, ``shift + squash(pre)`` (BeT: its chosen bin's centre and raw offset; the
others: 0 and the head's output), and ``features(obs)``, the representation under the head
(BeT: the GPT's last position), FISH's neighbour space. ``HeadOptions`` gives them the Policy
Decorator paper's "modified" variant (``tab:bet_modified``): a tanh on the regression output,
trained on actions times ``action_scale`` (scaled back when acting) so that tanh reaches them.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from tasks.errors import unknown_choice


@dataclass(frozen=True)
class WindowSpec:
    """A training sample for step t: obs[t-obs_horizon+1 .. t], actions[t+act_start .. +act_len).

    Indices outside the episode are clipped to its first/last step (repeat padding), which is
    also how the frozen policy pads its history at the start of an episode.
    """

    obs_horizon: int
    act_start: int
    act_len: int


ARCHITECTURES: dict[str, tuple[type, type]] = {}


def register_arch(name: str, config_cls: type) -> Callable[[type], type]:
    def deco(cls: type) -> type:
        if name in ARCHITECTURES:
            raise ValueError(f"architecture {name!r} is already registered")
        ARCHITECTURES[name] = (cls, config_cls)
        cls.arch_name = name
        return cls
    return deco


def get_arch(name: str) -> tuple[type, type]:
    if name not in ARCHITECTURES:
        raise unknown_choice("architecture", name, ARCHITECTURES)
    return ARCHITECTURES[name]


def mlp(sizes: list[int], activation: type[nn.Module] = nn.ReLU, dropout: float = 0.0) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(activation())
            if dropout:
                layers.append(nn.Dropout(dropout))
    return nn.Sequential(*layers)


@dataclass
class HeadOptions:
    """The regression head (the paper's fine-tuning bases, ``tab:bet_modified``).

    Args:
        tanh_head: squash the regression output with tanh (the "modified" base a fine-tuning
            actor can start from exactly, no dimension saturated).
        action_scale: train on (normalised) actions times this and divide predictions by it, so
            a tanh head reaches every demo action (the paper: Adroit x0.5). 1: unchanged.
    """

    tanh_head: bool = False
    action_scale: float = 1.0

    def __post_init__(self):
        if not 0 < self.action_scale <= 1:
            raise ValueError(f"model.action_scale must be in (0, 1], got {self.action_scale}")


class BaseModel(nn.Module):
    arch_name = ""
    stochastic = False  # does predict() draw random numbers
    has_dropout = False  # does the network have dropout layers (so it can act with them on)

    def __init__(self, obs_dim: int, act_dim: int, config):
        super().__init__()
        self.obs_dim, self.act_dim, self.config = obs_dim, act_dim, config
        self.tanh_head = bool(getattr(config, "tanh_head", False))
        self.action_scale = float(getattr(config, "action_scale", 1.0))

    # ---- the regression head's output transform (identity at the defaults, bit for bit) -------
    def squash(self, x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(x) if self.tanh_head else x

    def scaled(self, actions: torch.Tensor) -> torch.Tensor:
        """Normalised actions in the units the head is trained on."""
        return actions * self.action_scale if self.action_scale != 1 else actions

    def unscaled(self, actions: torch.Tensor) -> torch.Tensor:
        return actions / self.action_scale if self.action_scale != 1 else actions

    def regression_parts(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(shift, pre), each (B, A): the action at the window's last step is
        ``unscaled(shift + squash(pre))``."""
        raise NotImplementedError(f"{self.arch_name} has no regression head")

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        """(B, F): the representation the regression head reads at the window's last step."""
        raise NotImplementedError(f"{self.arch_name} exposes no features")

    @property
    def window(self) -> WindowSpec:
        raise NotImplementedError

    @property
    def obs_horizon(self) -> int:
        return self.window.obs_horizon

    @property
    def act_horizon(self) -> int:
        return 1

    def prepare(self, actions: torch.Tensor, generator: torch.Generator) -> None:
        """Fit data-dependent parts before training (default: nothing)."""

    def loss(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def predict(self, obs: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        raise NotImplementedError

    def dropout_rate(self) -> float:
        """The largest dropout probability in the network (attention dropout included)."""
        rates = [m.p for m in self.modules() if isinstance(m, nn.Dropout)]
        rates += [m.dropout for m in self.modules() if isinstance(m, nn.MultiheadAttention)]
        return max(rates, default=0.0)


def dropout_archs() -> list[str]:
    """Architectures whose networks have dropout layers."""
    return sorted(name for name, (cls, _) in ARCHITECTURES.items() if cls.has_dropout)


# ---- MLP ---------------------------------------------------------------------------------------

@dataclass
class MLPConfig(HeadOptions):
    """Args:
    hidden: width of each hidden layer.
    layers: number of hidden layers.
    """

    hidden: int = 256
    layers: int = 3


@register_arch("mlp", MLPConfig)
class MLPPolicy(BaseModel):
    """Behaviour cloning with an MLP on the current observation (MSE)."""

    def __init__(self, obs_dim, act_dim, config: MLPConfig):
        super().__init__(obs_dim, act_dim, config)
        self.net = mlp([obs_dim] + [config.hidden] * config.layers + [act_dim])

    @property
    def window(self):
        return WindowSpec(obs_horizon=1, act_start=0, act_len=1)

    def loss(self, obs, actions):
        return F.mse_loss(self.squash(self.net(obs[:, -1])), self.scaled(actions[:, 0]))

    def predict(self, obs, generator=None):
        return self.unscaled(self.squash(self.net(obs[:, -1])))[:, None]

    def regression_parts(self, obs):
        pre = self.net(obs[:, -1])
        return torch.zeros_like(pre), pre

    def features(self, obs):
        return self.net[:-1](obs[:, -1])


# ---- BC-RNN ------------------------------------------------------------------------------------

@dataclass
class RNNConfig(HeadOptions):
    """Args:
    hidden: LSTM hidden size (robomimic's BC-RNN default 400).
    layers: LSTM layers.
    history: observations in the window the LSTM runs over.
    """

    hidden: int = 400
    layers: int = 2
    history: int = 10


@register_arch("rnn", RNNConfig)
class RNNPolicy(BaseModel):
    """robomimic-style BC-RNN: an LSTM over the observation history, MSE at every position."""

    def __init__(self, obs_dim, act_dim, config: RNNConfig):
        super().__init__(obs_dim, act_dim, config)
        self.lstm = nn.LSTM(obs_dim, config.hidden, num_layers=config.layers, batch_first=True)
        self.head = nn.Linear(config.hidden, act_dim)

    @property
    def window(self):
        h = self.config.history
        return WindowSpec(obs_horizon=h, act_start=-(h - 1), act_len=h)

    def loss(self, obs, actions):
        out, _ = self.lstm(obs)
        return F.mse_loss(self.squash(self.head(out)), self.scaled(actions))

    def predict(self, obs, generator=None):
        out, _ = self.lstm(obs)
        return self.unscaled(self.squash(self.head(out[:, -1])))[:, None]

    def regression_parts(self, obs):
        pre = self.head(self.features(obs))
        return torch.zeros_like(pre), pre

    def features(self, obs):
        return self.lstm(obs)[0][:, -1]


# ---- CNN ---------------------------------------------------------------------------------------

@dataclass
class CNNConfig(HeadOptions):
    """Args:
    channels: width of each temporal convolution.
    history: observations the 1D convolutions run over.
    kernel: temporal kernel size.
    """

    channels: int = 128
    history: int = 10
    kernel: int = 3


@register_arch("cnn", CNNConfig)
class CNNPolicy(BaseModel):
    """A 1D temporal conv net over the state history (image encoders come with visual obs)."""

    def __init__(self, obs_dim, act_dim, config: CNNConfig):
        super().__init__(obs_dim, act_dim, config)
        c, k = config.channels, config.kernel
        self.conv = nn.Sequential(
            nn.Conv1d(obs_dim, c, k, padding=k // 2), nn.ReLU(),
            nn.Conv1d(c, c, k, padding=k // 2), nn.ReLU(),
            nn.Conv1d(c, c, k, padding=k // 2), nn.ReLU(),
        )
        self.head = mlp([c * 2, 256, act_dim])

    @property
    def window(self):
        return WindowSpec(obs_horizon=self.config.history, act_start=0, act_len=1)

    def features(self, obs):
        h = self.conv(obs.transpose(1, 2))  # (B, C, T)
        return torch.cat([h[:, :, -1], h.mean(-1)], dim=-1)

    def loss(self, obs, actions):
        return F.mse_loss(self.squash(self.head(self.features(obs))), self.scaled(actions[:, 0]))

    def predict(self, obs, generator=None):
        return self.unscaled(self.squash(self.head(self.features(obs))))[:, None]

    def regression_parts(self, obs):
        pre = self.head(self.features(obs))
        return torch.zeros_like(pre), pre


# ---- Behavior Transformer ----------------------------------------------------------------------

@dataclass
class BeTConfig(HeadOptions):
    """Behavior Transformer (paper appendix ``tab:bet_info``; official code notes 2.2).

    Args:
        context: observation window (paper: 10 or 20).
        clusters: k-means action bins (paper: 4 or 8; 16 for PushChair).
        layers / heads / embed: minGPT size (4 / 4 / 128, about 1M parameters).
        dropout: transformer dropout.
        focal_gamma: focal-loss gamma for the bin classifier.
        offset_weight: weight of the offset MSE (official code: 1000).
        kmeans_iters: Lloyd iterations for the bins.
    """

    context: int = 10
    clusters: int = 8
    layers: int = 4
    heads: int = 4
    embed: int = 128
    dropout: float = 0.1
    focal_gamma: float = 2.0
    offset_weight: float = 1000.0
    kmeans_iters: int = 50


@register_arch("bet", BeTConfig)
class BeTPolicy(BaseModel):
    """minGPT over the observation window; each position predicts a bin and per-bin offsets."""

    has_dropout = True

    def __init__(self, obs_dim, act_dim, config: BeTConfig):
        super().__init__(obs_dim, act_dim, config)
        c = config
        self.embed = nn.Linear(obs_dim, c.embed)
        self.pos = nn.Parameter(torch.zeros(1, c.context, c.embed))
        layer = nn.TransformerEncoderLayer(c.embed, c.heads, 4 * c.embed, c.dropout,
                                           activation="gelu", batch_first=True, norm_first=True)
        self.gpt = nn.TransformerEncoder(layer, c.layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(c.embed)
        self.head = nn.Linear(c.embed, c.clusters * (act_dim + 1))
        self.register_buffer("centers", torch.zeros(c.clusters, act_dim))
        self.register_buffer("causal_mask", torch.triu(torch.full((c.context, c.context), float("-inf")), 1))

    @property
    def window(self):
        k = self.config.context
        return WindowSpec(obs_horizon=k, act_start=-(k - 1), act_len=k)

    def prepare(self, actions, generator):
        self.centers.copy_(kmeans(self.scaled(actions), self.config.clusters, self.config.kmeans_iters, generator))

    def _trunk(self, obs):
        t = obs.shape[1]
        h = self.embed(obs) + self.pos[:, :t]
        return self.norm(self.gpt(h, mask=self.causal_mask[:t, :t], is_causal=True))

    def _heads(self, obs):
        out = self.head(self._trunk(obs))
        k = self.config.clusters
        return out[..., :k], out[..., k:].reshape(*out.shape[:-1], k, self.act_dim)

    def loss(self, obs, actions):
        actions = self.scaled(actions)
        logits, offsets = self._heads(obs)
        offsets = self.squash(offsets)
        target_bin = torch.cdist(actions, self.centers[None].expand(len(actions), -1, -1)).argmin(-1)
        logp = F.log_softmax(logits, -1).gather(-1, target_bin[..., None]).squeeze(-1)
        focal = -((1 - logp.exp()) ** self.config.focal_gamma * logp).mean()
        chosen = offsets.gather(-2, target_bin[..., None, None].expand(*target_bin.shape, 1, self.act_dim)).squeeze(-2)
        offset_loss = F.mse_loss(chosen, actions - self.centers[target_bin])
        return focal + self.config.offset_weight * offset_loss

    def predict(self, obs, generator=None):
        shift, pre = self.regression_parts(obs)
        return self.unscaled(shift + self.squash(pre))[:, None]

    def regression_parts(self, obs):
        logits, offsets = self._heads(obs)
        best = logits[:, -1].argmax(-1)  # the official code's choice: the most likely bin
        return self.centers[best], offsets[torch.arange(len(best)), -1, best]

    def window_parts(self, obs):
        """(shift, pre), each (B, T, A): the parts at every position of the window (its output
        window, which ROT's behaviour-cloning term covers)."""
        logits, offsets = self._heads(obs)
        best = logits.argmax(-1)
        return self.centers[best], offsets.gather(-2, best[..., None, None].expand(*best.shape, 1, self.act_dim)).squeeze(-2)

    def features(self, obs):
        return self._trunk(obs)[:, -1]


def kmeans(x: torch.Tensor, k: int, iters: int, generator: torch.Generator) -> torch.Tensor:
    """Lloyd's k-means with k-means++ seeding; empty clusters are re-seeded at random points."""
    n = len(x)
    centers = x[torch.randint(n, (1,), generator=generator)]
    for _ in range(1, k):
        d = torch.cdist(x, centers).min(1).values ** 2
        probs = d / d.sum() if d.sum() > 0 else torch.full_like(d, 1.0 / n)
        centers = torch.cat([centers, x[torch.multinomial(probs, 1, generator=generator)]])
    for _ in range(iters):
        assign = torch.cdist(x, centers).argmin(1)
        for j in range(k):
            members = x[assign == j]
            centers[j] = members.mean(0) if len(members) else x[torch.randint(n, (1,), generator=generator)][0]
    return centers


# ---- Diffusion Policy --------------------------------------------------------------------------

@dataclass
class DiffusionConfig:
    """Diffusion Policy, U-Net 1D with FiLM conditioning (paper ``tab:diffusion_info``).

    Down dims 64/128/256 (the official code's; about 4M parameters, which the paper states,
    whereas the table's 256/512/1024 would give ~65M).

    Args:
        obs_horizon / act_horizon / pred_horizon: 2 / 4 / 16.
        down_dims: U-Net channel widths.
        kernel: conv kernel size.
        groups: GroupNorm groups.
        step_embed: sinusoidal diffusion-step embedding size.
        train_steps: DDPM steps in training.
        inference_steps: DDIM steps when acting (the official online code uses 4).
    """

    obs_horizon: int = 2
    act_horizon: int = 4
    pred_horizon: int = 16
    down_dims: tuple[int, ...] = (64, 128, 256)
    kernel: int = 5
    groups: int = 8
    step_embed: int = 64
    train_steps: int = 100
    inference_steps: int = 4


@register_arch("diffusion", DiffusionConfig)
class DiffusionPolicy(BaseModel):
    """DDPM-trained epsilon predictor over action sequences; DDIM sampling when acting."""

    stochastic = True

    def __init__(self, obs_dim, act_dim, config: DiffusionConfig):
        super().__init__(obs_dim, act_dim, config)
        from diffusers import DDIMScheduler, DDPMScheduler

        c = config
        self.unet = ConditionalUnet1D(act_dim, obs_dim * c.obs_horizon, c.step_embed, list(c.down_dims),
                                      c.kernel, c.groups)
        sched = dict(num_train_timesteps=c.train_steps, beta_schedule="squaredcos_cap_v2",
                     clip_sample=True, prediction_type="epsilon")
        self.train_scheduler = DDPMScheduler(**sched)
        self.sample_scheduler = DDIMScheduler(**sched)
        self.sample_scheduler.set_timesteps(c.inference_steps)

    @property
    def window(self):
        c = self.config
        return WindowSpec(obs_horizon=c.obs_horizon, act_start=-(c.obs_horizon - 1), act_len=c.pred_horizon)

    @property
    def act_horizon(self):
        return self.config.act_horizon

    def loss(self, obs, actions, generator=None):
        """The DDPM denoising loss on (B, pred_horizon, A) sequences; noise and diffusion steps
        from ``generator`` (None: torch's global RNG, as base training draws them)."""
        noise = torch.randn(actions.shape, generator=generator, device=actions.device)
        steps = torch.randint(0, self.config.train_steps, (len(actions),), generator=generator,
                              device=actions.device if generator is None else generator.device).to(actions.device)
        noisy = self.train_scheduler.add_noise(actions, noise, steps)
        return F.mse_loss(self.unet(noisy, steps, obs.flatten(1)), noise)

    @torch.no_grad()
    def sample(self, obs, generator=None, noise=None):
        """(B, pred_horizon, A): a whole predicted sequence by DDIM (the one sampler: acting,
        and DIPO's targets), from noise drawn with ``generator``, or from the given initial noise
        ``noise`` (B, pred_horizon, A): DDIM with eta 0 is deterministic, so the sequence is then a
        function of (obs, noise) alone (DSRL steers it)."""
        c = self.config
        if noise is None:
            x = torch.randn((len(obs), c.pred_horizon, self.act_dim), generator=generator, device=obs.device)
        else:
            x = noise.to(obs.device, torch.float32).reshape(len(obs), c.pred_horizon, self.act_dim)
        cond = obs.flatten(1)
        for t in self.sample_scheduler.timesteps:
            eps = self.unet(x, t.expand(len(x)).to(obs.device), cond)
            x = self.sample_scheduler.step(eps, t, x).prev_sample
        return x

    @property
    def executed(self) -> slice:
        """The executed chunk's positions in a predicted sequence (it starts at the window's first frame)."""
        start = self.config.obs_horizon - 1
        return slice(start, start + self.config.act_horizon)

    def predict(self, obs, generator=None, noise=None):
        return self.sample(obs, generator, noise)[:, self.executed]


class SinusoidalEmbedding(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freqs = torch.exp(-math.log(10000) * torch.arange(half, device=t.device) / (half - 1))
        args = t.float()[:, None] * freqs[None]
        return torch.cat([args.sin(), args.cos()], dim=-1)


class ConvBlock(nn.Sequential):
    def __init__(self, cin: int, cout: int, kernel: int, groups: int):
        super().__init__(nn.Conv1d(cin, cout, kernel, padding=kernel // 2), nn.GroupNorm(groups, cout), nn.Mish())


class FiLMResBlock(nn.Module):
    """Two conv blocks; the condition predicts a per-channel scale and bias between them."""

    def __init__(self, cin: int, cout: int, cond_dim: int, kernel: int, groups: int):
        super().__init__()
        self.block1, self.block2 = ConvBlock(cin, cout, kernel, groups), ConvBlock(cout, cout, kernel, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * cout))
        self.skip = nn.Conv1d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x, cond):
        scale, bias = self.film(cond)[..., None].chunk(2, dim=1)
        return self.block2(self.block1(x) * scale + bias) + self.skip(x)


class ConditionalUnet1D(nn.Module):
    def __init__(self, act_dim: int, cond_dim: int, step_embed: int, down_dims: list[int],
                 kernel: int, groups: int):
        super().__init__()
        self.step_encoder = nn.Sequential(SinusoidalEmbedding(step_embed), nn.Linear(step_embed, 4 * step_embed),
                                          nn.Mish(), nn.Linear(4 * step_embed, step_embed))
        cdim = step_embed + cond_dim
        dims = [act_dim, *down_dims]
        self.down = nn.ModuleList()
        for i, (cin, cout) in enumerate(zip(dims[:-1], dims[1:])):
            last = i == len(dims) - 2
            self.down.append(nn.ModuleList([
                FiLMResBlock(cin, cout, cdim, kernel, groups), FiLMResBlock(cout, cout, cdim, kernel, groups),
                nn.Conv1d(cout, cout, 3, 2, 1) if not last else nn.Identity()]))
        mid = down_dims[-1]
        self.mid = nn.ModuleList([FiLMResBlock(mid, mid, cdim, kernel, groups) for _ in range(2)])
        self.up = nn.ModuleList()
        for cout, cin in reversed(list(zip(dims[1:-1], dims[2:]))):
            self.up.append(nn.ModuleList([
                FiLMResBlock(cin * 2, cout, cdim, kernel, groups), FiLMResBlock(cout, cout, cdim, kernel, groups),
                nn.ConvTranspose1d(cout, cout, 4, 2, 1)]))
        self.final = nn.Sequential(ConvBlock(down_dims[0], down_dims[0], kernel, groups), nn.Conv1d(down_dims[0], act_dim, 1))

    def forward(self, x, steps, cond):
        """x: (B, T, A) noisy actions; steps: (B,) diffusion steps; cond: (B, C) observations."""
        c = torch.cat([self.step_encoder(steps), cond], dim=-1)
        h = x.transpose(1, 2)
        skips = []
        for res1, res2, downsample in self.down:
            h = res2(res1(h, c), c)
            skips.append(h)
            h = downsample(h)
        for block in self.mid:
            h = block(h, c)
        for res1, res2, upsample in self.up:
            h = torch.cat([h, skips.pop()], dim=1)
            h = upsample(res2(res1(h, c), c))
        return self.final(h).transpose(1, 2)

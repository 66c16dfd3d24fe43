"""Image-conditioned base policies: a per-camera image encoder in front of any base architecture.

``VisualPolicy`` encodes each frame of an observation window, with the robot's state, into one
embedding and hands the embedding windows to an ordinary base model (Diffusion Policy by
default), trained end to end with random-shift augmentation. When acting, the encoder is frozen
and runs at the env boundary (``FrameEncoder``, the ``encoder`` of ``tasks.envs.make_vec_env``):
the frozen base, the residual actor and the critics all see the embedding, and replay buffers
store embeddings, not images, as the Policy Decorator authors' image script does.

Encoders: ``plain_conv``, the authors' small CNN (four 3x3 conv + max-pool stages of 16/32/64/128
channels, a 1x1 conv, then a 256-unit layer; at 64x64 the feature map is 4x4, larger frames are
max-pooled to 4x4), and ``resnet18``, the Diffusion Policy paper's ResNet-18 with GroupNorm in
place of BatchNorm and a spatial softmax in place of the global average pool.

The state beside the image is the robot's proprioception by default (``state=proprio``: the
suite's ``proprio_dim`` leading entries, Adroit's hand joints): the object and goal are seen only
in the image. ``state=full`` gives the task's whole state vector too (a privileged variant).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from tasks.dataset import NormStats
from tasks.errors import BenchError, unknown_choice

ENCODERS = ("plain_conv", "resnet18")
STATE_INPUTS = ("proprio", "full", "none")


@dataclass
class VisionConfig:
    """Args:
    encoder: ``plain_conv`` (the authors') or ``resnet18`` (GroupNorm, spatial softmax).
    features: image embedding size per camera.
    shift: random-shift augmentation in training, in pixels of the encoder's input (pad by it,
        crop back; 0 = none).
    state: the state beside the image: ``proprio``, ``full`` or ``none``.
    pool: average-pool each frame by this factor first (2: Adroit's 128x128 frames enter the
        encoder at 64x64, the authors' ManiSkill size and a quarter of the convolutions; 1: as
        rendered).
    """

    encoder: str = "plain_conv"
    features: int = 256
    shift: int = 4
    state: str = "proprio"
    pool: int = 1

    def __post_init__(self):
        if self.encoder not in ENCODERS:
            raise unknown_choice("vision.encoder", self.encoder, ENCODERS)
        if self.state not in STATE_INPUTS:
            raise unknown_choice("vision.state", self.state, STATE_INPUTS)
        if self.features < 1 or self.shift < 0 or self.pool < 1:
            raise BenchError(f"vision.features and vision.pool must be >= 1 and vision.shift >= 0, got "
                             f"{self.features}, {self.pool}, {self.shift}")


class PlainConv(nn.Module):
    def __init__(self, features: int, channels: int = 3):
        super().__init__()
        layers, cin = [], channels
        for cout in (16, 32, 64, 128):
            layers += [nn.Conv2d(cin, cout, 3, padding=1), nn.ReLU(), nn.MaxPool2d(2)]
            cin = cout
        self.cnn = nn.Sequential(*layers, nn.Conv2d(128, 128, 1), nn.ReLU(), nn.AdaptiveMaxPool2d(4))
        self.fc = nn.Sequential(nn.Linear(128 * 16, features), nn.ReLU())

    def forward(self, x):
        return self.fc(self.cnn(x).flatten(1))


class SpatialSoftmax(nn.Module):
    """Each channel's expected (x, y) under a softmax over its positions: 2 numbers a channel."""

    def forward(self, x):
        b, c, h, w = x.shape
        weights = x.flatten(2).softmax(-1).view(b, c, h, w)
        ys, xs = torch.linspace(-1, 1, h, device=x.device), torch.linspace(-1, 1, w, device=x.device)
        return torch.cat([(weights.sum(3) * ys).sum(-1), (weights.sum(2) * xs).sum(-1)], dim=1)


def _norm(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(channels // 16, channels)


class BasicBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.body = nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), _norm(cout), nn.ReLU(),
                                  nn.Conv2d(cout, cout, 3, 1, 1, bias=False), _norm(cout))
        self.skip = nn.Identity() if stride == 1 and cin == cout else nn.Sequential(
            nn.Conv2d(cin, cout, 1, stride, bias=False), _norm(cout))

    def forward(self, x):
        return F.relu(self.body(x) + self.skip(x))


class ResNet18(nn.Module):
    """ResNet-18 (trained from scratch) with GroupNorm; keypoints by spatial softmax, then linear."""

    def __init__(self, features: int, channels: int = 3):
        super().__init__()
        stages, cin = [], 64
        for cout, stride in ((64, 1), (128, 2), (256, 2), (512, 2)):
            stages += [BasicBlock(cin, cout, stride), BasicBlock(cout, cout, 1)]
            cin = cout
        self.net = nn.Sequential(nn.Conv2d(channels, 64, 7, 2, 3, bias=False), _norm(64), nn.ReLU(),
                                 nn.MaxPool2d(3, 2, 1), *stages, SpatialSoftmax())
        self.fc = nn.Linear(2 * 512, features)

    def forward(self, x):
        return self.fc(self.net(x))


def random_shift(images: torch.Tensor, pad: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """DrQ's augmentation: each (C, H, W) image padded by ``pad`` (edge pixels repeated) and
    cropped back at a random offset."""
    b, _, h, w = images.shape
    device = images.device
    padded = F.pad(images, (pad, pad, pad, pad), mode="replicate")
    dy, dx = torch.randint(0, 2 * pad + 1, (2, b, 1), generator=generator, device=device)
    rows, cols = torch.arange(h, device=device) + dy, torch.arange(w, device=device) + dx  # (B, H), (B, W)
    out = padded[torch.arange(b, device=device)[:, None, None], :, rows[:, :, None], cols[:, None, :]]
    return out.permute(0, 3, 1, 2)


class ImageEncoder(nn.Module):
    """(states (B, D) raw, frames (B, H, W, 3) uint8) -> (B, out_dim): image features, then the
    z-scored state inputs (the statistics are buffers, saved with the weights). A frame of
    ``cameras`` images side by side enters the CNN as their channels stacked (3 per camera), as
    the authors' ManiSkill code feeds its two 64x64 cameras."""

    def __init__(self, config: VisionConfig, state_dim: int, proprio_dim: int | None, cameras: int = 1):
        super().__init__()
        if config.state == "proprio" and proprio_dim is None:
            raise BenchError("vision.state=proprio: this task's state does not say which entries are the "
                             "robot's own; use vision.state=full or none")
        self.config, self.state_dim, self.proprio_dim, self.cameras = config, state_dim, proprio_dim, cameras
        self.state_dims = {"proprio": proprio_dim, "full": state_dim, "none": 0}[config.state]
        network = PlainConv if config.encoder == "plain_conv" else ResNet18
        self.cnn = network(config.features, 3 * cameras)
        self.register_buffer("state_mean", torch.zeros(self.state_dims))
        self.register_buffer("state_std", torch.ones(self.state_dims))
        self.out_dim = config.features + self.state_dims

    def set_state_stats(self, stats: NormStats) -> None:
        self.state_mean.copy_(torch.as_tensor(stats.obs_mean[:self.state_dims]))
        self.state_std.copy_(torch.as_tensor(stats.obs_std[:self.state_dims]).clamp_min(1e-6))

    def forward(self, states: torch.Tensor, frames: torch.Tensor, generator: torch.Generator | None = None,
                augment: bool | None = None) -> torch.Tensor:
        """``frames`` uint8, or float with the same 0-255 values; ``augment``: random shift (None:
        in training mode), its offsets drawn from ``generator``."""
        x = frames.permute(0, 3, 1, 2).float() / 255.0 - 0.5
        if self.cameras > 1:  # (B, 3, H, cameras * W) -> (B, 3 * cameras, H, W)
            x = torch.cat(x.chunk(self.cameras, dim=3), dim=1)
        if self.config.pool > 1:
            x = F.avg_pool2d(x, self.config.pool)
        if (self.training if augment is None else augment) and self.config.shift:
            x = random_shift(x, self.config.shift, generator)
        state = (states[:, :self.state_dims].float() - self.state_mean) / self.state_std
        return torch.cat([self.cnn(x), state], dim=1)


class VisualPolicy(nn.Module):
    """A base model (``policy``, any architecture, built on ``encoder.out_dim`` inputs) behind
    an image encoder; trained on (state, frame) windows, acting through its two parts."""

    def __init__(self, policy: nn.Module, encoder: ImageEncoder):
        super().__init__()
        self.policy, self.encoder = policy, encoder
        self.arch_name, self.window, self.act_dim = policy.arch_name, policy.window, policy.act_dim
        self.obs_dim = encoder.state_dim  # the task's state, beside the frames (the policy's own input is wider)

    def describe(self) -> dict:
        """What a checkpoint records to rebuild the encoder (``methods.base.frozen``)."""
        e = self.encoder
        return {"config": asdict(e.config), "state_dim": e.state_dim, "proprio_dim": e.proprio_dim,
                "cameras": e.cameras}

    @classmethod
    def build(cls, policy: nn.Module, described: dict) -> VisualPolicy:
        e = described
        return cls(policy, ImageEncoder(VisionConfig(**e["config"]), e["state_dim"], e["proprio_dim"],
                                        e.get("cameras", 1)))

    def embed(self, states: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        """(B, T, D) states and (B, T, H, W, 3) frames -> (B, T, out_dim)."""
        b, t = states.shape[:2]
        return self.encoder(states.flatten(0, 1), frames.flatten(0, 1)).view(b, t, -1)

    def prepare(self, actions, generator):
        self.policy.prepare(actions, generator)

    def loss(self, obs, actions):
        return self.policy.loss(self.embed(*obs), actions)


class FrameEncoder:
    """A frozen ``ImageEncoder`` as the env boundary's ``encoder``: numpy in, numpy out."""

    def __init__(self, encoder: ImageEncoder):
        self.module = encoder.eval().requires_grad_(False)
        self.out_dim = encoder.out_dim

    @torch.no_grad()
    def __call__(self, states: np.ndarray, frames: np.ndarray) -> np.ndarray:
        return self.module(torch.from_numpy(states), torch.from_numpy(frames)).numpy()


def embedding_stats(stats: NormStats, dim: int) -> NormStats:
    """The statistics the frozen base acts with on embeddings: identity on the observations (the
    encoder z-scores its state inputs itself), the dataset's action ranges."""
    return replace(stats, obs_mean=np.zeros(dim, np.float32), obs_std=np.ones(dim, np.float32))


def acting_parts(model: nn.Module, stats: NormStats):
    """(model, statistics, encoder) a base acts with: an image base as its policy on embeddings
    and its encoder frozen in place (a ``FrameEncoder``, for the envs); a state base as it is,
    with no encoder."""
    if not isinstance(model, VisualPolicy):
        return model, stats, None
    return model.policy, embedding_stats(stats, model.encoder.out_dim), FrameEncoder(model.encoder)


class RawFrames:
    """The env boundary's ``encoder`` for networks that train their own image encoder
    (``rl_encoder=drq``): each observation becomes one flat row, the state then the frame's
    pixels (float32 holding the 0-255 values exactly); image replay stores the columns from
    ``pixel_start`` on as uint8."""

    def __init__(self, state_dim: int, frame_shape: tuple[int, ...]):
        self.state_dim, self.frame_shape = state_dim, tuple(frame_shape)
        self.pixel_start = state_dim
        self.out_dim = state_dim + int(np.prod(frame_shape))

    def __call__(self, states: np.ndarray, frames: np.ndarray) -> np.ndarray:
        return np.concatenate([states.astype(np.float32), frames.reshape(len(frames), -1).astype(np.float32)], 1)

    def split(self, rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(states (B, D), frames (B, H, W, 3)) of flat rows."""
        return rows[:, :self.state_dim], rows[:, self.state_dim:].reshape(len(rows), *self.frame_shape)


class PixelEncoder(nn.Module):
    """An ``ImageEncoder`` on ``RawFrames`` rows: (B, state + pixels) -> (B, out_dim)."""

    def __init__(self, encoder: ImageEncoder, raw: RawFrames):
        super().__init__()
        self.encoder, self.raw = encoder, raw
        self.in_dim, self.out_dim, self.pixel_start = raw.out_dim, encoder.out_dim, raw.pixel_start

    def forward(self, rows: torch.Tensor, generator: torch.Generator | None = None,
                augment: bool = False) -> torch.Tensor:
        return self.encoder(*self.raw.split(rows), generator=generator, augment=augment)


def trainable_encoder(base_encoder: ImageEncoder, raw: RawFrames, init: str) -> PixelEncoder:
    """The networks' own encoder (DrQ): the base encoder's architecture and state statistics, its
    weights fresh (``init=scratch``) or the base's as a start (``init=base``); trainable."""
    encoder = ImageEncoder(base_encoder.config, base_encoder.state_dim, base_encoder.proprio_dim,
                           base_encoder.cameras)
    if init == "base":
        encoder.load_state_dict(base_encoder.state_dict())
    else:
        encoder.state_mean.copy_(base_encoder.state_mean)
        encoder.state_std.copy_(base_encoder.state_std)
    return PixelEncoder(encoder, raw)

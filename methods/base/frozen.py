"""The frozen base policy: the only face of a base model that online methods see.

``FrozenPolicy`` is batched over N envs and stateful per env: it keeps each env's observation
history (padded at episode start by repeating the first observation, as training windows are)
and, for chunked policies, a queue of the remaining actions of the current chunk. Online
methods call ``act`` once per env step, ``reset(mask)`` for envs that started a new episode, and
``peek(next_obs)`` for the base action at a next observation without changing any state.

Rollout modes: ``eval`` (the network in eval mode, the default) or ``dropout`` (dropout kept on
while acting, as the official Policy Decorator code runs BeT: a stochastic base). Dropout masks
come from the policy's own seeded generator, never from torch's global RNG.
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict
from pathlib import Path

import torch

from methods.base.models import BaseModel, dropout_archs, get_arch
from methods.base.vision import VisualPolicy
from tasks.dataset import NormStats
from tasks.errors import BenchError, unknown_choice

CHECKPOINT_FORMAT = 1
ROLLOUT_MODES = ("eval", "dropout")


def check_rollout_mode(model: BaseModel, mode: str) -> str:
    """``mode`` if ``model`` can act in it; a one-line ``BenchError`` otherwise."""
    if mode not in ROLLOUT_MODES:
        raise unknown_choice("rollout mode", mode, ROLLOUT_MODES)
    if mode == "dropout" and not model.dropout_rate() > 0:
        raise BenchError(f"rollout mode 'dropout' needs a base with dropout ({', '.join(dropout_archs())} "
                         f"with dropout > 0); this {model.arch_name} has none")
    return mode


class Normalizer:
    """Observations to z-scores; actions to [-1, 1] by the dataset's per-dimension range."""

    def __init__(self, stats: NormStats):
        self.stats = stats
        self.obs_mean = torch.as_tensor(stats.obs_mean)
        self.obs_std = torch.as_tensor(stats.obs_std).clamp_min(1e-6)
        lo, hi = torch.as_tensor(stats.act_min), torch.as_tensor(stats.act_max)
        self.act_center = (hi + lo) / 2
        self.act_half_range = ((hi - lo) / 2).clamp_min(1e-6)

    def obs(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.obs_mean) / self.obs_std

    def action(self, a: torch.Tensor) -> torch.Tensor:
        return (a - self.act_center) / self.act_half_range

    def unaction(self, a: torch.Tensor) -> torch.Tensor:
        return a * self.act_half_range + self.act_center


class FrozenPolicy:
    """A trained base model, frozen, acting in N envs at once.

    Args:
        model: the network (gradients off; eval mode, or train mode in ``dropout``).
        stats: the normalisation statistics it was trained with.
        num_envs: how many envs it acts in.
        seed: seeds the sampling of stochastic models (Diffusion Policy's noise).
        task_id: the task it was trained on (checked by online methods).
        rollout_mode: ``eval`` or ``dropout`` (see the module docstring).
        obs_encoder: turns the observations it is handed into the model's inputs first (an image
            base's frozen encoder, where the envs hand over raw frames: ``rl_encoder=drq``).
    """

    def __init__(self, model: BaseModel, stats: NormStats, num_envs: int, seed: int = 0,
                 task_id: str | None = None, rollout_mode: str = "eval", obs_encoder=None):
        self.obs_encoder = obs_encoder
        self.rollout_mode = check_rollout_mode(model, rollout_mode)
        self._dropout = rollout_mode == "dropout"
        self.model = model.eval().requires_grad_(False)
        self.norm = Normalizer(stats)
        self.num_envs, self.task_id = num_envs, task_id
        self.obs_dim, self.act_dim = model.obs_dim, model.act_dim
        self.history_len = model.obs_horizon
        self.chunk_len = model.act_horizon
        self.stochastic = model.stochastic or self._dropout
        self.generator = torch.Generator().manual_seed(seed)
        self.peek_generator = torch.Generator().manual_seed(seed + 1)
        self._history = torch.zeros(num_envs, self.history_len, self.obs_dim)
        self._fresh = torch.ones(num_envs, dtype=torch.bool)  # no observation seen this episode
        self._queue = torch.zeros(num_envs, self.chunk_len, self.act_dim)
        self._queue_pos = torch.full((num_envs,), self.chunk_len)  # chunk_len means empty
        self.chunk_started = torch.zeros(num_envs, dtype=torch.bool)
        self.compute_seconds = 0.0  # time spent in the model (for the engine's time split)

    def reset(self, env_mask: torch.Tensor | None = None) -> None:
        """Forget history and queued actions of the envs in ``env_mask`` (all if None)."""
        mask = torch.ones(self.num_envs, dtype=torch.bool) if env_mask is None else env_mask.bool()
        self._fresh |= mask
        self._queue_pos[mask] = self.chunk_len

    def _check(self, obs: torch.Tensor) -> torch.Tensor:
        if self.obs_encoder is not None:
            start = time.perf_counter()
            with torch.no_grad():
                obs = self.obs_encoder(obs)
            self.compute_seconds += time.perf_counter() - start
        if obs.shape != (self.num_envs, self.obs_dim):
            raise BenchError(f"base policy expects observations of shape ({self.num_envs}, {self.obs_dim}), "
                             f"got {tuple(obs.shape)}")
        return obs.float()

    def _pushed(self, obs: torch.Tensor) -> torch.Tensor:
        """The histories after appending ``obs`` (fresh envs are padded with it)."""
        x = self.norm.obs(obs)
        history = torch.cat([self._history[:, 1:], x[:, None]], dim=1)
        history[self._fresh] = x[self._fresh, None].expand(-1, self.history_len, -1)
        return history

    @torch.no_grad()
    def act(self, obs: torch.Tensor, active: torch.Tensor | None = None) -> torch.Tensor:
        """The base action for each env at ``obs`` (N, obs_dim); advances history and chunks.

        Only envs in ``active`` (default all) advance; the others' rows of the result are
        meaningless. ``chunk_started`` tells which envs began a new chunk in this call.
        """
        obs = self._check(obs)
        active = torch.ones(self.num_envs, dtype=torch.bool) if active is None else active.bool()
        history = self._pushed(obs)
        self._history[active] = history[active]
        self._fresh &= ~active
        need = active & (self._queue_pos >= self.chunk_len)
        if need.any():
            self._queue[need] = self._predict(self._history[need], self.generator)
            self._queue_pos[need] = 0
        self.chunk_started = need
        action = self._queue[torch.arange(self.num_envs), self._queue_pos.clamp(max=self.chunk_len - 1)]
        self._queue_pos += active.long()
        return self.norm.unaction(action)

    def push(self, obs: torch.Tensor, active: torch.Tensor | None = None) -> None:
        """Advance the windows of the envs in ``active`` (default all) by ``obs`` without acting
        (actors that read the window)."""
        active = torch.ones(self.num_envs, dtype=torch.bool) if active is None else active.bool()
        self._history[active] = self._pushed(self._check(obs))[active]
        self._fresh &= ~active

    def _predict(self, history: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        start = time.perf_counter()
        if self.model.training != self._dropout:  # set per call: policies may share one model
            self.model.train(self._dropout)
        if self._dropout:
            # torch's dropout draws from the global RNG: seed it from our generator inside a fork,
            # so the masks depend on this policy's seed alone and the caller's RNG is untouched
            seed = int(torch.randint(2**62, (), generator=generator))
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(seed)
                out = self.model.predict(history, generator)
        else:
            out = self.model.predict(history, generator)
        self.compute_seconds += time.perf_counter() - start
        return out

    @torch.no_grad()
    def chunk_from_noise(self, noise: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
        """(n, chunk_len, act_dim) env actions: the executed chunk a diffusion base samples from the
        initial noise ``noise`` (n, pred_horizon * act_dim, or (n, pred_horizon, act_dim)) by its
        deterministic DDIM, at the windows of the envs in ``rows`` (default all) as last pushed or
        acted on. Changes no state and draws nothing (DSRL steers this noise)."""
        if not hasattr(self.model, "sample_scheduler"):
            raise BenchError(f"only a diffusion base samples from a given initial noise; this is a {self.model.arch_name}")
        history = self._history if rows is None else self._history[rows]
        start = time.perf_counter()
        if self.model.training:
            self.model.train(False)
        out = self.model.predict(history, noise=noise)
        self.compute_seconds += time.perf_counter() - start
        return self.norm.unaction(out)

    def current_chunk(self) -> torch.Tensor:
        """(N, chunk_len, act_dim): every env's current chunk, in env action units."""
        return self.norm.unaction(self._queue)

    @torch.no_grad()
    def peek(self, next_obs: torch.Tensor, continuing: torch.Tensor | None = None) -> torch.Tensor:
        """The action ``act(next_obs)`` would return, without changing any state.

        Args:
            next_obs: (N, obs_dim) observations after the current step.
            continuing: envs whose episode goes on (default all); for the others the base
                action is computed as at the start of a new episode from ``next_obs``.
        """
        next_obs = self._check(next_obs)
        continuing = torch.ones(self.num_envs, dtype=torch.bool) if continuing is None else continuing.bool()
        history = self._peek_history(next_obs, continuing)
        queued = continuing & (self._queue_pos < self.chunk_len)
        action = torch.empty(self.num_envs, self.act_dim)
        if queued.any():
            action[queued] = self._queue[queued, self._queue_pos[queued]]
        if (~queued).any():
            action[~queued] = self._predict(history[~queued], self.peek_generator)[:, 0]
        return self.norm.unaction(action)

    @torch.no_grad()
    def peek_chunk(self, next_obs: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """A fresh chunk (n, chunk_len, act_dim) at ``next_obs`` for the envs in ``rows``,
        continuing their histories, ignoring queued actions and changing no state. Online
        methods use it for the base action at an episode's final observation."""
        history = self._peek_history(self._check(next_obs), torch.ones(self.num_envs, dtype=torch.bool))
        return self.norm.unaction(self._predict(history[rows], self.peek_generator))

    def window(self) -> torch.Tensor:
        """(N, history, obs_dim): every env's normalised observation window, as last acted on."""
        return self._history.clone()

    def peek_window(self, next_obs: torch.Tensor) -> torch.Tensor:
        """(N, history, obs_dim): the windows ``act(next_obs)`` would act on, episodes going on."""
        return self._peek_history(self._check(next_obs), torch.ones(self.num_envs, dtype=torch.bool))

    def _peek_history(self, next_obs: torch.Tensor, continuing: torch.Tensor) -> torch.Tensor:
        saved_fresh = self._fresh.clone()
        self._fresh |= ~continuing
        history = self._pushed(next_obs)
        self._fresh = saved_fresh
        return history

    def state_dict(self) -> dict:
        """Per-env histories, queues and sampling RNGs, so a resumed rollout continues exactly."""
        return {"history": self._history.clone(), "fresh": self._fresh.clone(), "queue": self._queue.clone(),
                "queue_pos": self._queue_pos.clone(), "generator": self.generator.get_state(),
                "peek_generator": self.peek_generator.get_state(), "rollout_mode": self.rollout_mode}

    def load_state_dict(self, state: dict) -> None:
        mode = state.get("rollout_mode", "eval")  # states saved before rollout modes were eval
        if mode != self.rollout_mode:
            raise BenchError(f"base-policy state was saved in rollout mode {mode!r}, "
                             f"this policy acts in {self.rollout_mode!r}")
        self._history, self._fresh = state["history"].clone(), state["fresh"].clone()
        self._queue, self._queue_pos = state["queue"].clone(), state["queue_pos"].clone()
        self.generator.set_state(state["generator"])
        self.peek_generator.set_state(state["peek_generator"])


# ---- checkpoints -------------------------------------------------------------------------------

def checkpoint_payload(model: BaseModel, stats: NormStats, task_id: str, extra: dict | None = None,
                       rollout_mode: str = "eval") -> dict:
    """What a base checkpoint holds: weights, config, normalisation stats (plain types);
    ``rollout_mode`` is the mode the base prefers to act in. An image base (``VisualPolicy``)
    adds ``vision``, what rebuilds its encoder; its ``obs_dim`` is the embedding's."""
    inner = model.policy if isinstance(model, VisualPolicy) else model
    config = {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(inner.config).items()}
    payload = {"format": CHECKPOINT_FORMAT, "arch": inner.arch_name, "task": task_id,
               "obs_dim": inner.obs_dim, "act_dim": inner.act_dim, "config": config,
               "stats": stats.to_dict(), "state_dict": model.state_dict(), "extra": extra or {},
               "rollout_mode": check_rollout_mode(inner, rollout_mode)}
    if isinstance(model, VisualPolicy):
        payload["vision"] = model.describe()
    return payload


def save_checkpoint(path: str | os.PathLike, model: BaseModel, stats: NormStats, task_id: str,
                    extra: dict | None = None, rollout_mode: str = "eval") -> Path:
    """Write ``checkpoint_payload`` atomically (a torch zip); the base store writes it through
    ``bench.rundir`` instead, for its I/O error handling."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = checkpoint_payload(model, stats, task_id, extra, rollout_mode)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return path


def load_model(path: str | os.PathLike, task_id: str | None = None) -> tuple[BaseModel, NormStats, dict]:
    """Read a checkpoint (``weights_only=True``); reject another task's or a malformed one.

    The payload's ``rollout_mode`` is the mode the base prefers ("eval" for older checkpoints).
    An image base comes back as a ``VisualPolicy`` (``payload["vision"]`` set).
    """
    path = Path(path)
    if not path.is_file():
        raise BenchError(f"base-policy checkpoint not found: {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
        arch_cls, config_cls = get_arch(payload["arch"])
        config = config_cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in payload["config"].items()})
    except BenchError:
        raise
    except Exception as error:  # torch's own message is long and asks the user to file an issue
        first = str(error).strip().splitlines()[0][:160] if str(error).strip() else ""
        if "weights only" in first.lower() or type(error).__name__ in ("UnpicklingError", "RuntimeError", "EOFError"):
            first = "not a checkpoint bench wrote (or a truncated one)"
        elif isinstance(error, KeyError):
            first = f"not a checkpoint bench wrote (it has no {first})"
        raise BenchError(f"cannot read base-policy checkpoint {path}: {type(error).__name__}: {first}") from None
    if task_id is not None and payload["task"] != task_id:
        raise BenchError(f"checkpoint {path.name} was trained on {payload['task']}, not {task_id}")
    model = arch_cls(payload["obs_dim"], payload["act_dim"], config)
    if "vision" in payload:
        model = VisualPolicy.build(model, payload["vision"])
    try:
        model.load_state_dict(payload["state_dict"])
    except RuntimeError as error:
        first = str(error).strip().splitlines()[0]
        raise BenchError(f"checkpoint {path.name} does not fit its architecture: {first}") from None
    payload.setdefault("rollout_mode", "eval")
    return model, NormStats.from_dict(payload["stats"]), payload


def resolve_rollout_mode(model: BaseModel, payload: dict, requested: str | None = None) -> str:
    """The mode to act in: ``requested``, else the checkpoint's preferred one; checked."""
    return check_rollout_mode(model, requested or payload.get("rollout_mode", "eval"))


def load_frozen_policy(path: str | os.PathLike, num_envs: int, task_id: str | None = None,
                       seed: int = 0, expect_dims: tuple[int, int] | None = None,
                       rollout_mode: str | None = None) -> FrozenPolicy:
    """Load a checkpoint as a ``FrozenPolicy``; ``expect_dims`` = (obs_dim, act_dim) of the env;
    ``rollout_mode`` None acts in the checkpoint's preferred mode."""
    model, stats, payload = load_model(path, task_id)
    if isinstance(model, VisualPolicy):
        raise BenchError(f"checkpoint {Path(path).name} is an image base: it acts on the embeddings of its encoder "
                         "(bench.training.load_base with obs_mode='rgb')")
    if expect_dims is not None and (model.obs_dim, model.act_dim) != tuple(expect_dims):
        raise BenchError(f"checkpoint {Path(path).name} has obs/action dims {(model.obs_dim, model.act_dim)}, "
                         f"the env has {tuple(expect_dims)}")
    return FrozenPolicy(model, stats, num_envs, seed=seed, task_id=payload["task"],
                        rollout_mode=resolve_rollout_mode(model, payload, rollout_mode))

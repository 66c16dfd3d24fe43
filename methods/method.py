"""The method plugin interface and registry.

A method is a small class on the shared engine's hooks (methods_spec sections 11-12): how it
acts (behaviour selection, actor I/O, stored extras), the single critic-action map used for
data, target and actor terms, optional overrides of the SAC target, critic and actor losses,
and lifecycle callbacks (episode ends, evaluations, state for checkpoints). The engine owns
envs, buffer, networks, updates, evaluation, metrics and checkpoints.

Register with ``@register_method``; external packages register through the ``bench.methods``
entry-point group, and ``load_plugin(path)`` imports a user's file.
"""

from __future__ import annotations

import importlib.metadata
import importlib.util
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import torch

from tasks.errors import BenchError, unknown_choice
from tasks.registry import TaskSpec

# What the engine asks for when it calls ``act``.
WARMUP = "warmup"          # before learning starts: random exploration
EXPLORE = "explore"        # collecting training data
EVAL = "eval"              # the reported evaluation: deterministic
EVAL_BASE = "eval_base"    # the base policy alone (every curve's step-0 point)
CURRICULUM = "curriculum"  # a method's own evaluation (JSRL's combined policy)
MODES = (WARMUP, EXPLORE, EVAL, EVAL_BASE, CURRICULUM)


@dataclass
class ActOut:
    """One decision for N envs.

    Args:
        action: (N, chunk, act_dim) env actions (chunk = 1 unless the base acts in chunks).
        actor_out: (N, actor_out_dim) what the learned actor produced (stored as the action).
        extras: per-env rows the buffer stores besides (e.g. the base action at s).
    """

    action: torch.Tensor
    actor_out: torch.Tensor
    extras: dict[str, torch.Tensor] = field(default_factory=dict)


@dataclass
class MethodContext:
    """What a method is built with.

    Args:
        spec: the task.
        num_envs / eval_envs: parallel training and evaluation envs.
        make_base: (num_envs, seed) -> a fresh ``FrozenPolicy``; None for methods without a base.
        base_arch: the base's architecture name (picks per-task defaults such as H and alpha).
        chunk: env steps per decision (the base's action chunk; 1 without a base).
        seed: the run's seed.
        generator: the method's own RNG (its state is checkpointed by the engine).
    """

    spec: TaskSpec
    num_envs: int
    eval_envs: int
    make_base: Callable | None
    base_arch: str | None
    chunk: int
    seed: int
    generator: torch.Generator


@dataclass
class NoOptions:
    pass


class Method:
    """Base class: a plain SAC agent acting on the raw observation. Override what differs."""

    name: ClassVar[str] = ""
    Config: ClassVar[type] = NoOptions
    uses_base: ClassVar[bool] = False  # needs a base policy
    learns: ClassVar[bool] = True      # False: nothing is collected or trained (e.g. the base alone)
    description: ClassVar[str] = ""

    def __init__(self, cfg, ctx: MethodContext):
        self.cfg, self.ctx = cfg, ctx
        self.spec = ctx.spec
        self.obs_dim, self.act_dim, self.chunk = ctx.spec.obs_dim, ctx.spec.act_dim, ctx.chunk
        self.generator = ctx.generator
        self.agent = None  # set by the engine once the networks exist (``attach``)

    # ---- sizes the engine builds networks and buffer from -------------------------------------
    @property
    def actor_in_dim(self) -> int:
        return self.obs_dim

    @property
    def actor_out_dim(self) -> int:
        return self.chunk * self.act_dim

    @property
    def critic_action_dim(self) -> int:
        return self.actor_out_dim

    def extra_fields(self) -> dict[str, int]:
        """Extra per-transition fields and widths the buffer must keep."""
        return {}

    def attach(self, agent) -> None:
        self.agent = agent

    # ---- acting -------------------------------------------------------------------------------
    def act(self, obs: torch.Tensor, mode: str, step: int) -> ActOut:
        """A decision for every env at ``obs``. ``step`` counts decisions summed over envs (the
        unit of the official code's schedules)."""
        out = self.policy_output(obs, mode)
        return ActOut(out.view(len(obs), self.chunk, self.act_dim), out)

    def policy_output(self, obs: torch.Tensor, mode: str, actor_in: torch.Tensor | None = None) -> torch.Tensor:
        """The learned actor's output: uniform before learning starts, sampled while exploring,
        tanh(mean) when evaluating."""
        n = len(obs)
        if mode == WARMUP:
            return torch.rand(n, self.actor_out_dim, generator=self.generator) * 2 - 1
        x = obs if actor_in is None else actor_in
        with torch.no_grad():
            out, _ = self.agent.actor(x, self.generator, deterministic=mode != EXPLORE)
        return out

    def eval_act(self, obs: torch.Tensor, mode: str) -> torch.Tensor:
        """(N, act_dim): one env step of evaluation (``EVAL``, ``EVAL_BASE`` or ``CURRICULUM``)."""
        return self.act(obs, mode, 0).action[:, 0]

    def observe(self, obs: torch.Tensor, active: torch.Tensor) -> None:
        """Observations inside a chunk (after its first env step), for envs still running."""

    def after_decision(self, next_obs: torch.Tensor, final_obs: torch.Tensor, done: torch.Tensor) -> dict:
        """Called after every training decision, before it is stored. ``next_obs`` is what the next
        decision acts on (new episodes already begun where ``done``); ``final_obs`` is each
        episode's true last observation. Reset per-episode state of ``done`` envs here, and
        return extras that belong to s' (e.g. the base action there)."""
        return {}

    def reset_eval(self, mask: torch.Tensor) -> None:
        """Evaluation envs in ``mask`` start a new episode."""

    # ---- SAC hooks ------------------------------------------------------------------------------
    def actor_input(self, obs: torch.Tensor, batch: dict, next_state: bool) -> torch.Tensor:
        return obs

    def critic_action(self, actor_out: torch.Tensor, batch: dict, next_state: bool) -> torch.Tensor:
        """The one map from actor output (+ stored extras) to the critic's action input, used
        for data (stored actor_out), target (at s') and actor terms alike."""
        return actor_out

    def td_target(self, agent, batch: dict, beta: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        return agent.sac_target(batch, self, beta, generator)

    def critic_loss_extra(self, agent, batch: dict, generator: torch.Generator) -> torch.Tensor | float:
        return 0.0

    def actor_loss(self, agent, batch: dict, default: torch.Tensor, log_prob: torch.Tensor) -> torch.Tensor:
        return default

    # ---- lifecycle ------------------------------------------------------------------------------
    def on_episodes(self, episodes: list) -> None:
        """Training episodes that finished in the last decision."""

    def on_eval(self, engine, result, step: int) -> dict:
        """After each reported evaluation; returns extra metrics for its row."""
        return {}

    def train_metrics(self) -> dict[str, float]:
        """Extra training metrics for the log (e.g. the exploration probability)."""
        return {}

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:
        pass


# ---- registry ---------------------------------------------------------------------------------

_METHODS: dict[str, type[Method]] = {}
_BUILTINS = ("methods.plugins.policy_decorator", "methods.plugins.jsrl", "methods.plugins.base_only",
             "methods.plugins.sac")
_discovered = False


def register_method(cls: type[Method]) -> type[Method]:
    """Class decorator: make a ``Method`` subclass available by its ``name``."""
    if not cls.name:
        raise ValueError(f"{cls.__name__} has no name")
    if cls.name in _METHODS and _METHODS[cls.name] is not cls:
        existing = _METHODS[cls.name]
        if f"{existing.__module__}.{existing.__qualname__}" != f"{cls.__module__}.{cls.__qualname__}":
            raise BenchError(f"method {cls.name!r} is registered twice ({existing.__module__} and {cls.__module__})")
    _METHODS[cls.name] = cls
    return cls


def _discover() -> None:
    global _discovered
    if _discovered:
        return
    _discovered = True
    for module in _BUILTINS:
        importlib.import_module(module)
    for entry in importlib.metadata.entry_points(group="bench.methods"):
        try:
            entry.load()
        except Exception as error:  # a broken third-party plugin must not break the others
            print(f"bench: warning: plugin {entry.name} ({entry.value}) failed to load: {error}", file=sys.stderr)


def load_plugin(path: str | Path) -> None:
    """Import a Python file that registers methods (``--plugin``)."""
    path = Path(path)
    if not path.is_file():
        raise BenchError(f"plugin file not found: {path}")
    name = f"bench_plugin_{path.stem}_{abs(hash(str(path.resolve())))}"
    if name in sys.modules:
        return
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except Exception as error:
        del sys.modules[name]
        raise BenchError(f"plugin {path} failed to import: {type(error).__name__}: {error}") from None


def get_method(name: str) -> type[Method]:
    _discover()
    if name not in _METHODS:
        raise unknown_choice("method", name, sorted(_METHODS))
    return _METHODS[name]


def list_methods() -> list[type[Method]]:
    _discover()
    return [_METHODS[k] for k in sorted(_METHODS)]


class BaseDrivenMethod(Method):
    """A method built around a frozen base policy.

    It keeps two ``FrozenPolicy`` instances (training and evaluation envs have their own
    histories), computes the base action at s' once per decision and reuses it as the next
    decision's base action (so the stored ``base_next`` is exactly the action the base took
    there; at an episode's end it is a fresh chunk at the final observation), and runs chunked
    bases decision by decision in training and step by step in evaluation.
    """

    uses_base = True

    def __init__(self, cfg, ctx: MethodContext):
        super().__init__(cfg, ctx)
        if ctx.make_base is None:
            raise BenchError(f"method {self.name!r} needs a base policy")
        self.base = ctx.make_base(ctx.num_envs, ctx.seed)
        self.eval_base = ctx.make_base(ctx.eval_envs, ctx.seed + 7919)
        self._next_base: torch.Tensor | None = None  # (N, chunk*A): the base's chunk at the current obs
        k = self.chunk
        self._eval_out = torch.zeros(ctx.eval_envs, k, self.act_dim)  # per-env chunk of actor output
        self._eval_pos = torch.zeros(ctx.eval_envs, dtype=torch.long)

    def extra_fields(self) -> dict[str, int]:
        return {"base": self.chunk * self.act_dim, "base_next": self.chunk * self.act_dim}

    def base_chunk(self, obs: torch.Tensor) -> torch.Tensor:
        """(N, chunk*A): the training base's chunk at ``obs`` (computed once per decision)."""
        if self._next_base is None:
            self.base.act(obs)
            self._next_base = self.base.current_chunk().flatten(1).clone()
        return self._next_base

    def observe(self, obs: torch.Tensor, active: torch.Tensor) -> None:
        self.base.act(obs, active)

    def after_decision(self, next_obs, final_obs, done) -> dict:
        base_next = torch.empty(len(next_obs), self.chunk * self.act_dim)
        if done.any():
            base_next[done] = self.base.peek_chunk(final_obs, done).flatten(1)
        self.base.reset(done)
        self._next_base = None
        base_next[~done] = self.base_chunk(next_obs)[~done]
        return {"base_next": base_next}

    def reset_eval(self, mask: torch.Tensor) -> None:
        self.eval_base.reset(mask)
        self._eval_pos[mask] = 0

    def eval_step(self, obs: torch.Tensor, mode: str) -> torch.Tensor:
        """One env step of evaluation: (base action (N, A), actor output for this step (N, A)
        or None). The actor is queried when an env starts a base chunk, with that chunk."""
        base = self.eval_base.act(obs)
        if mode == EVAL_BASE:
            return base, None
        started = self.eval_base.chunk_started
        if started.any():
            chunk = self.eval_base.current_chunk()[started].flatten(1)
            self._eval_out[started] = self.eval_output(obs[started], chunk, mode).view(-1, self.chunk, self.act_dim)
            self._eval_pos[started] = 0
        out = self._eval_out[torch.arange(len(obs)), self._eval_pos.clamp(max=self.chunk - 1)]
        self._eval_pos += 1
        return base, out

    def eval_output(self, obs: torch.Tensor, base_chunk: torch.Tensor, mode: str) -> torch.Tensor:
        """The actor's output for a new chunk during evaluation."""
        return self.policy_output(obs, mode)

    def state_dict(self) -> dict:
        return {"base": self.base.state_dict(), "eval_base": self.eval_base.state_dict(),
                "next_base": self._next_base}

    def load_state_dict(self, state: dict) -> None:
        self.base.load_state_dict(state["base"])
        self.eval_base.load_state_dict(state["eval_base"])
        self._next_base = state["next_base"]

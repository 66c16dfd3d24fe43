"""The method interface and registry.

A method is a small class on the shared engine (``methods.engine``): the engine owns envs,
buffer, networks (``SACAgent``), updates, evaluation, metrics and checkpoints; a method says how
to act and how its actions map into the SAC losses. Override only what differs.

**Declaring a method** (class attributes)

| attribute | meaning |
|---|---|
| ``name``, ``description`` | registry name (``--method NAME``) and a one-line description |
| ``Config`` | a dataclass of options with typed defaults; ``__post_init__`` validates (a ``ValueError`` becomes a one-line ``--set method.KEY`` error). ``--set method.KEY=V`` reaches every field |
| ``uses_base`` / ``learns`` | needs a frozen base policy / trains anything at all |
| ``ablations`` | ``{family: [(variant suffix, overrides), ...]}`` for ``bench run --ablation`` |
| ``eval_metrics`` | extra columns of ``on_eval``'s rows that results and plots should keep |
| ``run_defaults`` | ``--set``-style overrides applied after the profile and before the user's (RLPD's LayerNorm critic) |
| ``relabels_episodes`` | hold each training episode's rows until it ends and pass them through ``relabel_episode`` |
| ``random_warmup`` | act in ``WARMUP`` (random) until learning starts; False: ``EXPLORE`` from the first decision (a pretrained or base actor) |
| ``offline_ratio`` (property) | the share of each update batch drawn from ``offline_transitions()`` (0: none; RLPD 0.5) |
| ``pretrain_updates`` (property) | updates on offline batches alone before the first env step (Cal-QL's offline phase; 0: none). Those batches also carry ``mc_return`` |
| ``backbones`` | the RL cores the method runs on (``("sac",)``; Policy Decorator and Residual RL also ``"ppo"``, ``--set backbone=ppo``) |
| ``image_obs`` | can run on image observations (``obs_mode=rgb``): it reads the observation only as a vector (the frozen encoder's embedding, or with ``rl_encoder=drq`` the raw rows its agent encodes) and never reaches into the base's own inputs (default False; the base alone, Policy Decorator, Residual RL and JSRL: True) |
| ``refuses_base(arch)`` (classmethod) | why the method cannot run on a base of that architecture (None: it can), checked before any work |
| ``evaluation_steers_training`` | ``on_eval`` changes what training does (JSRL's curriculum): evaluations cannot run beside training (``engine.eval_worker``) |
| ``base_at_step0`` (property) | the step-0 evaluation is ``EVAL_BASE``, the base alone (default: ``uses_base``; FISH's own VINN base too; see Records) |

**Hooks** (``self.generator`` is the method's RNG, checkpointed by the engine; ``ctx.demos(n)``
loads the task's demonstrations; N is the number of envs, A the action width, D the observation
width, chunk the base's action chunk, 1 without a base)

| hook | called | gets / must return |
|---|---|---|
| ``act(obs, mode, step)`` | each training decision (``WARMUP`` before learning starts if ``random_warmup``, then ``EXPLORE``); ``step`` counts decisions summed over envs | obs (N, D); ``ActOut``: env actions (N, chunk, A), what to store as the actor's output (N, ``actor_out_dim``), extras to store (dict of (N, width)) |
| ``policy_output(obs, mode, actor_in=None)`` | by ``act`` / ``eval_output`` (the defaults call it) | (N, ``actor_out_dim``): the actor at ``actor_in`` (default ``obs``): uniform in [-1, 1] in ``WARMUP``, sampled in ``EXPLORE``, tanh(mean) otherwise; no gradient |
| ``base_chunk(obs)`` (``ResidualMethod``) | by ``act``, once per decision (cached until ``after_decision``) | (N, chunk * A): the training base's chunk at ``obs``; ``act`` returns it in ``extras["base"]`` |
| ``eval_act(obs, mode)`` | each evaluation env step, for all N evaluation envs (those done and waiting for the others too: their rows are ignored); ``mode``: ``EVAL`` (the reported policy, deterministic), ``EVAL_BASE`` (the base alone, for step 0), ``CURRICULUM`` (the method's own) | obs (N, D); (N, A) actions |
| ``eval_step(obs, mode)`` (``BasePolicyMethod``) | by ``eval_act``, once per evaluation env step | (the evaluation base's action (N, A), this step's slice of the actor output (N, A), or None for ``EVAL_BASE``); it calls ``eval_output`` for the envs whose base starts a chunk |
| ``eval_output(obs, base_chunk, mode)`` (``BasePolicyMethod``) | by ``eval_step``, at a step where n >= 1 evaluation envs' bases start a new chunk (with chunk 1: every step, for every env); ``mode``: ``EVAL`` or ``CURRICULUM`` | obs (n, D): the rows of those n envs only, not of every env; base_chunk (n, chunk * A): their new chunks; returns (n, chunk * A), handed out one step (A) at a time (default: ``policy_output(obs, mode)``) |
| ``reset_eval(mask)`` | evaluation envs in ``mask`` (N,) start an episode | - |
| ``observe(obs, active)`` | inside a chunk, after its first env step | - |
| ``after_decision(next_obs, final_obs, done)`` | after each decision, before it is stored | extras at s' (dict of (N, width)) |
| ``actor_input(obs, batch, next_state)`` | in every SAC update: the actor's input at s or s' | tensor |
| ``critic_action(actor_out, batch, next_state)`` | the ONE map from actor output (+ stored extras) to the critic's action, used for data, target and actor terms alike | (B, ``critic_action_dim``) |
| ``reward_transform(reward)`` | on every stored reward, online and offline, after ``reward_shift`` and before n-step sums and Monte-Carlo returns | the reward the critic learns from (default: unchanged; Cal-QL's scale and bias). Reported success and returns stay the env's |
| ``critic_loss_extra(agent, batch, generator)`` | added to the critic loss (Cal-QL's conservative term) | scalar |
| ``actor_loss(agent, batch, default, log_prob)`` | replaces the actor loss (ROT/FISH BC terms) | scalar |
| ``ppo_weight(rows)`` | PPO only: each rollout row's weight in the policy loss | (n,) tensor, or None for all 1 |
| ``pretrain_update(agent, batch, generator)`` | each update of the offline phase (``pretrain_updates``); ``batch`` is offline rows or None | dict of loss tensors (default: a SAC update on ``batch``; ROT: behaviour cloning) |
| ``relabel_episode(rows)`` | with ``relabels_episodes``, once per finished or cut training episode, before it is stored | its rows, e.g. with new rewards (ROT's optimal-transport reward) |
| ``offline_transitions()`` | once, when the engine is built, if ``offline_ratio`` or ``pretrain_updates`` > 0 | one dict of (T, ...) rows per episode, every buffer field, rewards unshifted (``methods.offline.demo_transitions`` makes them from demos) |
| ``on_eval(result, step, evaluate)`` | after each reported evaluation, the step-0 one included; ``evaluate(mode, episodes)`` runs another one (JSRL's curriculum). Never for a method that does not learn (its one evaluation of the base stands at every grid step) | dict of extra row values (eval.csv columns; ``eval_metrics`` names those results keep) |
| ``train_metrics()`` | once per training-log row: every ``engine.log_every`` env steps, and every 5% of an offline phase | dict of floats (train.csv rows) |
| ``resolved()`` | once per start of ``bench train`` (a resume records it again), into run.json's ``method_resolved`` | the option values actually used (defaults looked up); the default records ``{}`` |
| ``state_dict()`` / ``load_state_dict(state)`` | checkpoints | tensors and plain values |
| ``eval_state()`` / ``load_eval_state(state)`` | with ``engine.eval_worker``: what an evaluation changes that the next one starts from (the evaluation base's histories and RNG): the evaluation worker keeps its own, and hands it back with each result for the checkpoint | tensors and plain values |

The critics: ``agent.q(obs, action)`` returns (``sac.num_critics``, N), one row per critic
(``.min(0).values`` is SAC's pessimistic value); ``agent.q(obs, action, target=True)`` the
target critics'.

**Acting and learning.** ``self.agent`` (None for a method that does not learn) is what
``act``, ``eval_act`` and ``eval_output`` act with: on ``engine.device=cpu`` the learner itself;
on a GPU a copy on the CPU, beside the simulators, refreshed after each round of updates, so
acting tensors stay on the CPU. The update hooks (``actor_input``, ``critic_action``,
``critic_loss_extra``, ``actor_loss``, ``pretrain_update``) get batches on ``engine.device``
and the learner as their ``agent`` argument; ``to(device)`` moves what they read there. The
env clips every executed action to the task's bounds, [-1, 1] per dimension
(``tasks.envs.VecTaskEnv.step``); what ``act`` stores and ``critic_action`` returns are not
clipped: a critic that takes base + residual sees the unclipped sum unless ``critic_action``
clamps it (Policy Decorator's ``critic_input=sum`` does not; FISH clamps its executed action in
``act`` and ``eval_act``).

**Records.** eval.csv gets a row per evaluation: at step 0, every ``engine.eval_every`` env
steps and at the end. The step-0 row is the base alone (``EVAL_BASE``, policy ``base``) for
every method with ``base_at_step0``, by design: each curve starts from the success the method
is judged against, and the learned part is first evaluated at ``eval_every``. train.csv is
written at the first log row, once the run reaches ``engine.log_every`` env steps (or at the
first 5% of an offline phase): a shorter run has none.

**Non-finite values.** A non-finite value among the losses of a round of updates (every value
an update returns) stops the run as ``failed`` (``Diverged``, exit status 1, no DONE). A
non-finite ``env_step``, ``success_once``, ``success_at_end``, ``return`` or ``length`` in
eval.csv marks the run ``damaged`` (left out of plots and tables, named by ``bench status``);
the extra columns of ``on_eval`` and the values of train.csv (``train_metrics``) are written as
they are and not checked.

**The evaluation worker** (``engine.eval_worker=True``): evaluations run in a forked copy of the
run. Each starts from the method's ``state_dict()`` as it was when the evaluation was due and
the worker's own ``eval_state()``; what ``eval_act``, ``eval_output`` and ``on_eval`` change
there (a counter, a list) stays in the worker, except the ``eval_state()`` it hands back and
the dict ``on_eval`` returns. So a counter of evaluation events that ``train_metrics`` reports
stays at its training-side value, and a value ``act`` changes reaches ``on_eval`` only through
``state_dict()`` (else as it was at the fork, the first evaluation); a method whose ``on_eval``
changes training sets ``evaluation_steers_training``.

**Modes and errors.** The mode constants ``WARMUP``, ``EXPLORE``, ``EVAL``, ``EVAL_BASE`` and
``CURRICULUM`` (and ``MODES``) are this module's: ``from methods.method import EVAL, EXPLORE``.
A ``BenchError`` raised by a method (in ``__init__``, a hook) is the user's error: one line
on stderr, exit status 2 (the run is recorded ``failed`` with it); a
``ValueError`` of ``Config.__post_init__`` becomes a one-line ``--set`` error, exit 2, before any
work; any other exception is a bug: a traceback, exit status 1, the run ``failed``.

Sizes the engine builds networks and buffer from: ``actor_in_dim``, ``actor_out_dim``,
``critic_action_dim`` and ``extra_fields()`` (``{name: width}`` of the extras ``act`` and
``after_decision`` return); ``make_actor(sac_cfg)`` may supply the actor itself (fine-tuning the
base: ``sac_finetune``), ``make_agent(sac_cfg)`` the whole off-policy update (``dipo``).

Methods on a frozen base subclass ``BasePolicyMethod`` (the base and its evaluation twin,
evaluation chunk bookkeeping); residual methods subclass ``ResidualMethod``, which also stores
the base action at s and s' once per decision (``base_chunk(obs)`` gives it to ``act``, which
returns it in ``extras["base"]``; docs/writing-a-method.md and ``examples/gated_residual.py``);
methods whose actor is the base network subclass ``methods.finetune.BaseActorMethod``; methods
mixing demos into their batches subclass ``methods.offline.OfflineMethod``. Register with ``@register_method``; external
packages register through the ``bench.methods`` entry-point group, and ``load_plugin(path)``
imports a user's file.
"""

from __future__ import annotations

import hashlib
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

# What the engine asks for when it calls ``act`` / ``eval_act``.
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
        backbone: the RL core the run learns with, ``sac`` or ``ppo`` (``methods.ppo``).
        demos: (num_demos or None) -> the task's ``DemoDataset`` (the run's ``--demos`` file, else
            the task's source, as for base training); loaded only when called.
        obs_dim: the observation width the method sees (an image base's embedding; None: the task's state).
    """

    spec: TaskSpec
    num_envs: int
    eval_envs: int
    make_base: Callable | None
    base_arch: str | None
    chunk: int
    seed: int
    generator: torch.Generator
    demos: Callable | None = None
    backbone: str = "sac"
    obs_dim: int | None = None


@dataclass
class NoOptions:
    pass


Ablations = dict[str, list[tuple[str, tuple[str, ...]]]]


class Method:
    """Base class: a plain SAC agent acting on the raw observation."""

    name: ClassVar[str] = ""
    description: ClassVar[str] = ""
    Config: ClassVar[type] = NoOptions
    uses_base: ClassVar[bool] = False
    learns: ClassVar[bool] = True
    ablations: ClassVar[Ablations] = {}
    eval_metrics: ClassVar[tuple[str, ...]] = ()
    run_defaults: ClassVar[tuple[str, ...]] = ()
    relabels_episodes: ClassVar[bool] = False
    random_warmup: ClassVar[bool] = True
    backbones: ClassVar[tuple[str, ...]] = ("sac",)
    image_obs: ClassVar[bool] = False
    evaluation_steers_training: ClassVar[bool] = False

    def __init__(self, cfg, ctx: MethodContext):
        self.cfg, self.ctx = cfg, ctx
        self.spec = ctx.spec
        self.obs_dim, self.act_dim, self.chunk = ctx.obs_dim or ctx.spec.obs_dim, ctx.spec.act_dim, ctx.chunk
        self.generator = ctx.generator
        self.agent = None  # set by the engine once the networks exist

    # ---- sizes ----------------------------------------------------------------------------------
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
        return {}

    @classmethod
    def refuses_base(cls, arch: str) -> str | None:
        """Why this method cannot run on a base of architecture ``arch`` (None: it can). Checked
        before any base is trained or demo generated; ``bench run --methods all`` skips such
        methods with this reason."""
        return None

    @classmethod
    def refuses_rollout(cls, cfg, mode: str) -> str | None:
        """Why this method, with method config ``cfg``, cannot run on a base acting in rollout
        mode ``mode`` (``eval`` or ``dropout``; None: it can). Checked when a sweep starts, once
        the base checkpoints are known; ``bench run --methods all`` skips such runs."""
        return None

    def make_agent(self, sac_cfg):
        """The agent that replaces SAC's on the off-policy loop (DIPO's), or None for SAC. It has
        ``SACAgent``'s interface: ``update(batch, method, generator, actor) -> losses``,
        ``optimizers()``, ``actor`` and the ``nn.Module`` state."""
        return None

    def make_actor(self, sac_cfg):
        """The actor network, if not the engine's default (``SquashedGaussianActor``): called as
        ``actor(x, generator, deterministic=False, clip_noise=False) -> (action, log_prob)``."""
        return None

    @property
    def base_at_step0(self) -> bool:
        """The step-0 evaluation is ``EVAL_BASE`` (the base alone): methods on a base, and FISH's
        own nearest-neighbour base."""
        return self.uses_base

    @property
    def offline_ratio(self) -> float:
        return 0.0

    @property
    def pretrain_updates(self) -> int:
        return 0

    def offline_transitions(self) -> list[dict[str, torch.Tensor]]:
        return []

    def pretrain_update(self, agent, batch: dict | None, generator: torch.Generator) -> dict[str, torch.Tensor]:
        """One update of the offline phase; ``batch``: offline rows (None without offline transitions)."""
        if batch is None:
            raise BenchError(f"method {self.name!r} pretrains on offline transitions but has none")
        return agent.update(batch, self, generator)

    def relabel_episode(self, rows: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """With ``relabels_episodes``: one env's finished (or cut) episode, (T, ...) rows as they
        would be stored (reward already shifted); returns the rows to store."""
        return rows

    # ---- acting -------------------------------------------------------------------------------
    def act(self, obs: torch.Tensor, mode: str, step: int) -> ActOut:
        """``step`` counts decisions summed over envs (the unit of the official code's schedules)."""
        out = self.policy_output(obs, mode)
        return ActOut(out.view(len(obs), self.chunk, self.act_dim), out)

    def policy_output(self, obs: torch.Tensor, mode: str, actor_in: torch.Tensor | None = None) -> torch.Tensor:
        """The learned actor's output: uniform in WARMUP, sampled in EXPLORE, tanh(mean) otherwise."""
        if mode == WARMUP:
            return torch.rand(len(obs), self.actor_out_dim, generator=self.generator) * 2 - 1
        x = obs if actor_in is None else actor_in
        if getattr(self.agent, "encoder", None) is not None:  # the networks' own image encoder (rl_encoder=drq)
            x = self.agent.actor_features(x)
        with torch.no_grad():
            out, _ = self.agent.actor(x, self.generator, deterministic=mode != EXPLORE)
        return out

    def eval_act(self, obs: torch.Tensor, mode: str) -> torch.Tensor:
        return self.act(obs, mode, 0).action[:, 0]

    def reset_eval(self, mask: torch.Tensor) -> None:
        pass

    def observe(self, obs: torch.Tensor, active: torch.Tensor) -> None:
        pass

    def after_decision(self, next_obs: torch.Tensor, final_obs: torch.Tensor, done: torch.Tensor) -> dict:
        """``next_obs`` is what the next decision acts on (new episodes already begun where
        ``done``); ``final_obs`` is each episode's true last observation."""
        return {}

    # ---- SAC maps and losses --------------------------------------------------------------------
    def actor_input(self, obs: torch.Tensor, batch: dict, next_state: bool) -> torch.Tensor:
        return obs

    def critic_action(self, actor_out: torch.Tensor, batch: dict, next_state: bool) -> torch.Tensor:
        return actor_out

    def reward_transform(self, reward: torch.Tensor) -> torch.Tensor:
        """The reward the critic learns from, given the shifted one (``engine.reward_shift``)."""
        return reward

    def critic_loss_extra(self, agent, batch: dict, generator: torch.Generator) -> torch.Tensor | float:
        return 0.0

    def ppo_weight(self, rows: dict) -> torch.Tensor | None:
        return None

    def actor_loss(self, agent, batch: dict, default: torch.Tensor, log_prob: torch.Tensor) -> torch.Tensor:
        return default

    # ---- lifecycle ------------------------------------------------------------------------------
    def on_eval(self, result, step: int, evaluate: Callable) -> dict:
        return {}

    def train_metrics(self) -> dict[str, float]:
        return {}

    def resolved(self) -> dict:
        return {}

    def base_seconds(self) -> float:
        """Seconds spent in base-policy forward passes (the engine's time split)."""
        return 0.0

    def to(self, device: torch.device) -> None:
        """Move the tensors the update hooks read (demonstrations, say) to the learner's device
        (``engine.device``; called only when it is not the CPU). Acting keeps the CPU's."""

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:
        pass

    def eval_state(self) -> dict:
        return {}

    def load_eval_state(self, state: dict) -> None:
        pass


class ChunkQueue:
    """Per-env queues of executed action chunks, each refilled when it runs out: the evaluation
    of a method that executes chunks of its own (DIPO's fine-tuned sampler, DSRL's steered base)."""

    def __init__(self, envs: int, chunk: int, act_dim: int):
        self.actions = torch.zeros(envs, chunk, act_dim)
        self.pos = torch.full((envs,), chunk, dtype=torch.long)  # empty: the first step fills it

    def step(self, refill) -> torch.Tensor:
        """(envs, A): each env's next action; ``refill(need)`` gives the (n, chunk, A) new chunks
        of the envs in boolean mask ``need``, whose queues ran out."""
        need = self.pos >= self.actions.shape[1]
        if need.any():
            self.actions[need] = refill(need)
            self.pos[need] = 0
        action = self.actions[torch.arange(len(self.pos)), self.pos]
        self.pos += 1
        return action

    def reset(self, mask: torch.Tensor) -> None:
        self.pos[mask] = self.actions.shape[1]


class BasePolicyMethod(Method):
    """A method that owns a frozen base policy: one for the training envs, one for the
    evaluation envs (each keeps its own per-env history), and the evaluation bookkeeping for
    chunked bases (the learned part is queried when an env starts a base chunk)."""

    uses_base = True

    def __init__(self, cfg, ctx: MethodContext):
        super().__init__(cfg, ctx)
        if ctx.make_base is None:
            raise BenchError(f"method {self.name!r} needs a base policy")
        self.base = ctx.make_base(ctx.num_envs, ctx.seed)
        self.eval_base = ctx.make_base(ctx.eval_envs, ctx.seed + 7919)
        self._eval_out = torch.zeros(ctx.eval_envs, self.chunk, self.act_dim)  # per-env chunk of actor output
        self._eval_pos = torch.zeros(ctx.eval_envs, dtype=torch.long)

    def reset_eval(self, mask: torch.Tensor) -> None:
        self.eval_base.reset(mask)
        self._eval_pos[mask] = 0

    def eval_step(self, obs: torch.Tensor, mode: str) -> tuple[torch.Tensor, torch.Tensor | None]:
        """One evaluation env step: (base action (N, A), this step's actor output (N, A), or None
        for ``EVAL_BASE``)."""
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

    def base_seconds(self) -> float:
        return self.base.compute_seconds + self.eval_base.compute_seconds

    def state_dict(self) -> dict:
        return {"base": self.base.state_dict(), "eval_base": self.eval_base.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.base.load_state_dict(state["base"])
        self.eval_base.load_state_dict(state["eval_base"])

    def eval_state(self) -> dict:
        return {"eval_base": self.eval_base.state_dict(), "eval_base_seconds": self.eval_base.compute_seconds}

    def load_eval_state(self, state: dict) -> None:
        self.eval_base.load_state_dict(state["eval_base"])
        self.eval_base.compute_seconds = state["eval_base_seconds"]


class ResidualMethod(BasePolicyMethod):
    """A base-policy method whose critic needs the base action at s and s' (stored as ``base``
    and ``base_next``). The base action at s' is computed once and reused as the next
    decision's base action, so the stored ``base_next`` is exactly what the base did there (at
    an episode's end, a fresh chunk at the true final observation)."""

    def __init__(self, cfg, ctx: MethodContext):
        super().__init__(cfg, ctx)
        self._next_base: torch.Tensor | None = None  # (N, chunk*A): the base's chunk at the current obs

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

    def state_dict(self) -> dict:
        return {**super().state_dict(), "next_base": self._next_base}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self._next_base = state["next_base"]


# ---- registry ---------------------------------------------------------------------------------

_METHODS: dict[str, type[Method]] = {}
_BUILTINS = ("methods.plugins.policy_decorator", "methods.plugins.jsrl", "methods.plugins.base_only",
             "methods.plugins.sac", "methods.plugins.rlpd", "methods.plugins.calql",
             "methods.plugins.rot", "methods.plugins.fish", "methods.plugins.sac_finetune",
             "methods.plugins.ppo_finetune", "methods.plugins.dipo", "methods.plugins.resfit",
             "methods.plugins.dsrl")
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


def load_plugin(path: str | Path) -> dict:
    """Import a Python file that registers methods (``--plugin``); returns {path, sha256, methods}."""
    path = Path(path)
    if not path.is_file():
        raise BenchError(f"plugin file not found: {path}")
    source = path.read_bytes()
    record = {"path": str(path.resolve()), "sha256": hashlib.sha256(source).hexdigest()}
    # a name stable across processes (pickling by SLURM, reruns), unique per file and content
    name = f"bench_plugin_{path.stem}_{hashlib.sha1(record['path'].encode()).hexdigest()[:10]}"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        try:
            spec.loader.exec_module(module)
        except Exception as error:
            del sys.modules[name]
            raise BenchError(f"plugin {path} failed to import: {type(error).__name__}: {error}") from None
    record["methods"] = sorted(n for n, c in _METHODS.items() if c.__module__ == name)
    return record


BACKBONES = ("sac", "ppo")


def refusal(cls: type[Method], base: str | None, backbone: str = "sac", obs_mode: str = "state") -> str | None:
    """Why ``cls`` cannot run with this base architecture, backbone and observation mode (None: it can)."""
    if obs_mode != "state" and not cls.image_obs:
        able = ", ".join(m.name for m in list_methods() if m.image_obs)
        return f"{cls.name} cannot run on image observations (obs_mode {obs_mode}); those that can: {able}"
    if backbone not in BACKBONES:
        return unknown_choice("backbone", backbone, BACKBONES).args[0]
    if cls.learns and backbone not in cls.backbones:  # the base alone learns nothing: any backbone's reference
        hint = " (--set backbone=ppo)" if cls.backbones == ("ppo",) else ""
        return f"{cls.name} runs on the {' and '.join(cls.backbones)} backbone{hint}, not {backbone}"
    return cls.refuses_base(base) if cls.uses_base and base is not None else None


def get_method(name: str) -> type[Method]:
    _discover()
    if name not in _METHODS:
        raise unknown_choice("method", name, sorted(_METHODS))
    return _METHODS[name]


def list_methods() -> list[type[Method]]:
    _discover()
    return [_METHODS[k] for k in sorted(_METHODS)]


def all_ablations() -> dict[str, list[str]]:
    """{ablation family: names of the methods that declare it}."""
    families: dict[str, list[str]] = {}
    for cls in list_methods():
        for family in cls.ablations:
            families.setdefault(family, []).append(cls.name)
    return families


def all_eval_metrics() -> tuple[str, ...]:
    return tuple(dict.fromkeys(m for cls in list_methods() for m in cls.eval_metrics))

"""The online RL engine every method runs on: collect, store, update, evaluate, log, checkpoint.

One loop for all methods (``Engine.run``). Per decision it asks the method for actions (a chunk
of env steps for chunked bases; env steps are always counted in simulator steps), steps the
envs, lets the method record what belongs to s', stores one transition per env (reward summed
over the chunk and shifted by ``reward_shift``: sparse success {0, 1} becomes {-1, 0}; then the
method's ``reward_transform``, Cal-QL's scale and bias;
``terminated`` stops bootstrapping, truncation does not, and ``next_obs`` is the true final
observation), and after every ``training_freq`` decisions runs ``training_freq * utd`` SAC
updates once learning starts.

Methods that learn from demonstrations add three things (``methods.method``): offline rows kept
in a second buffer and mixed into every batch (``offline_ratio``, RLPD), an offline phase of
``pretrain_updates`` before the first env step (Cal-QL, ROT's behaviour cloning), and episodes
held until they end and relabelled before they are stored (``relabels_episodes``, ROT and FISH's
transport rewards).

With ``--set backbone=ppo`` the same loop learns on-policy (``methods.ppo``): the buffer holds
one rollout of ``ppo.rollout`` decisions per env, ``update`` runs PPO on it once it is full and
empties it, and a checkpoint cut marks each env's last row as the end of its episode.

Evaluation follows one protocol (``methods.evaluation``): fixed seeds, exactly E episodes, the
deterministic policy; at step 0 the base alone, then every ``eval_every`` env steps and at the
end. Metrics are tidy rows handed to a ``RunStore`` (bench writes them to the run directory;
the engine knows no files).

Resuming. Every ``checkpoint_every`` env steps, and at the end, the engine ends all training
episodes in progress (stored as time-limit truncations, which SAC bootstraps through) and saves
networks, optimisers, entropy coefficient, RNG states, counters, method state, metrics and the
buffer. Because the cut happens in uninterrupted runs too, a run killed at any moment and
restarted from its last checkpoint produces exactly the same metrics on CPU, and a finished
run extended to more steps continues as if it had been asked for them from the start.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import math
import sys
import time
from dataclasses import dataclass, field
from typing import Protocol

import torch

from methods.evaluation import EvalResult, evaluate
from methods.forked import ForkedWorker
from methods.method import EVAL, EVAL_BASE, EXPLORE, WARMUP, Method
from methods.offline import mc_returns
from methods.ppo import PPOAgent, PPOConfig
from methods.replay import NStepReturns, ReplayBuffer
from methods.sac import SACAgent, SACConfig
from tasks.envs import SIM_BACKENDS

CHECKPOINT_FORMAT = 2
PRECISIONS = ("fp32", "bf16")


class Diverged(RuntimeError):
    """A loss became NaN or infinite."""


class RunStore(Protocol):
    """Where the engine's results go (``bench.rundir.RunFiles`` writes a run directory)."""

    def write_evals(self, rows: list[dict]) -> None: ...
    def write_train(self, rows: list[dict]) -> None: ...
    def save_checkpoint(self, state: dict) -> None: ...
    def load_checkpoint(self) -> dict | None: ...


@dataclass
class EngineConfig:
    """The loop's budget and cadence (all in env steps unless said otherwise). Defaults are the
    official code's (its notes, section 1.7); the ``quick`` profile scales them to a CPU.

    Args:
        total_steps: simulator steps of training, summed over envs (None: the paper's 3M, 4M for
            chunked bases).
        num_envs: parallel training envs.
        eval_every: env steps between evaluations (plus one at step 0 and one at the end).
        eval_episodes: episodes per evaluation (exactly this many, fixed seeds).
        eval_envs: parallel evaluation envs.
        checkpoint_every: env steps between checkpoints (each ends the training episodes in progress).
        log_every: env steps between training-log rows.
        save_buffer: include the replay buffer in checkpoints (needed for an exact resume).
        reward_shift: added to each decision's summed reward (-1: sparse success -> {-1, 0}).
        threads: CPU threads of torch and of numpy's BLAS (None: their defaults).
        tensorboard: also write the logged metrics as TensorBoard events (the CSVs stay the record).
        precision: ``fp32``, or ``bf16``: the updates under bfloat16 autocast (weights, optimiser
            state and buffer stay fp32). Faster only where the CPU has AMX or on a GPU; it changes
            the numbers, so no profile turns it on (``benchmarks/update_profile.py`` measures it).
        device: where everything that learns lives: the networks, the replay buffers and the
            updates (``auto``: CUDA when torch sees it, else the CPU; ``cpu``, ``cuda``, ``cuda:N``).
            Acting stays on the CPU beside the simulators, with a copy of the networks refreshed
            after each round of updates (one device-to-host copy per round); on the CPU there is
            no copy and nothing changes.
        env_workers: 0 steps the simulators in the training process; W > 0 steps the training
            envs (and, separately, the evaluation envs) in W worker processes each, all at once,
            with the same results (``tasks.workers``), for nodes with more cores than runs.
        sim_backend: ``cpu`` (one simulator per env, any task); ``gpu``: a ManiSkill task's envs
            all in one scene of ManiSkill's GPU simulation (``tasks.maniskill_batch``; the
            training envs in one scene, the evaluation envs in another); ``cpu_batched``: that
            code on ManiSkill's CPU simulation (one env per scene: for tests).
        compile: ``torch.compile`` the off-policy update (compiles for tens of seconds first; fused
            elementwise ops round differently, so it is an option, off by default).
        eval_worker: run the evaluations in a forked copy of the run while training goes on (for
            a spare core: ``methods.forked``), with the same episodes, seeds and numbers; each
            row is written when its result comes in, at the latest at the next checkpoint. It
            needs ``threads=1`` (a forked child runs one torch thread, and one thread is what
            makes its numbers the in-process ones), a CPU device and per-env CPU simulators (in
            this process or in ``env_workers``: the worker then drives the evaluation envs'
            workers, which the run leaves to it); a method whose evaluations steer training
            (JSRL's curriculum) refuses it.
    """

    total_steps: int | None = None
    num_envs: int = 16
    eval_every: int = 50_000
    eval_episodes: int = 50
    eval_envs: int = 5
    checkpoint_every: int = 100_000
    log_every: int = 20_000
    save_buffer: bool = True
    reward_shift: float = -1.0
    threads: int | None = None
    tensorboard: bool = False
    precision: str = "fp32"
    device: str = "auto"
    env_workers: int = 0
    sim_backend: str = "cpu"
    compile: bool = False
    eval_worker: bool = False

    def __post_init__(self):
        resolve_device(self.device)  # a clear error before any work
        if self.env_workers < 0:
            raise ValueError(f"env_workers must be >= 0, got {self.env_workers}")
        if self.sim_backend not in SIM_BACKENDS:
            raise ValueError(f"sim_backend must be one of {', '.join(SIM_BACKENDS)}, got {self.sim_backend!r}")
        if self.sim_backend == "gpu" and not torch.cuda.is_available():
            raise ValueError(f"sim_backend=gpu (ManiSkill's GPU simulation): torch {torch.__version__} sees no CUDA device")
        if self.sim_backend != "cpu" and self.env_workers:
            raise ValueError(f"sim_backend={self.sim_backend} steps one batched scene: env_workers must be 0")
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {self.precision!r}")
        for name in ("total_steps", "num_envs", "eval_every", "eval_episodes", "eval_envs",
                     "checkpoint_every", "log_every"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")


    def eval_worker_refusal(self) -> str | None:
        """Why ``eval_worker`` cannot run with these settings (None: it can). Checked once every
        setting is in (``--set`` order must not matter), by ``bench`` before any work and by the engine."""
        if not self.eval_worker:
            return None
        if self.threads != 1:
            return (f"engine.eval_worker=True needs engine.threads=1 (got {self.threads}): a forked evaluation runs "
                    "one torch thread, which gives the in-process numbers only at one thread")
        if self.sim_backend != "cpu" or resolve_device(self.device).type != "cpu":
            return ("engine.eval_worker=True forks the run: it needs engine.device=cpu and sim_backend=cpu "
                    "(CUDA and a batched scene do not survive a fork)")
        return None


def resolve_device(name: str) -> torch.device:
    """``engine.device`` as a torch device (``auto``: CUDA when torch sees it)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError:
        device = None
    if device is None or device.type not in ("cpu", "cuda"):
        raise ValueError(f"device must be auto, cpu, cuda or cuda:N, got {name!r}")
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {name}: torch {torch.__version__} sees no CUDA device (use auto or cpu)")
    return device


@dataclass
class Counters:
    """Where the loop is; saved and restored as a whole."""

    env_steps: int = 0
    decisions: int = 0
    updates: int = 0
    pending: int = 0  # decisions collected since the last round of updates
    next_eval: int = 0
    next_checkpoint: int = 0
    next_log: int = 0
    pretrained: bool = False  # the method's offline phase is done (or it has none)


@dataclass
class LogWindow:
    """What happened since the last training-log row."""

    env_steps: int = 0
    seconds: dict[str, float] = field(default_factory=dict)
    success: list[float] = field(default_factory=list)
    returns: list[float] = field(default_factory=list)
    lengths: list[float] = field(default_factory=list)
    losses: dict[str, torch.Tensor] = field(default_factory=dict)  # summed, on the device
    updates: int = 0


class Engine:
    """Runs one method on one task, handing results to ``store``.

    Args:
        cfg: the loop's settings (``total_steps`` resolved).
        sac: the SAC settings.
        method: the method instance (already built with its context).
        train_env / eval_env: ``VecTaskEnv``-like envs.
        store: where metrics and checkpoints go (``RunStore``).
        seed: the run's seed (sampling, evaluation seeds).
        progress: print a line per evaluation on stderr.
        tensorboard: a ``SummaryWriter``-like object (``add_scalar``), or None.
        ppo: the PPO settings to learn on-policy with (``methods.ppo``) instead of SAC; the buffer
            then holds one rollout (``ppo.rollout`` decisions per env) and is emptied by each update.
        obs_encoder: builds the SAC networks' own observation encoder (an image ``PixelEncoder``:
            ``rl_encoder=drq``), trained by the critic loss; the buffer keeps the observations'
            columns from its ``pixel_start`` on as uint8 pixels.
    """

    def __init__(self, cfg: EngineConfig, sac: SACConfig, method: Method, train_env, eval_env, store: RunStore,
                 seed: int, progress: bool = True, label: str = "", tensorboard=None, ppo: PPOConfig | None = None,
                 obs_encoder=None):
        if cfg.total_steps is None:
            raise ValueError("EngineConfig.total_steps must be resolved before the engine is built")
        self.cfg, self.sac, self.method, self.env, self.eval_env = cfg, sac, method, train_env, eval_env
        self.store, self.seed, self.progress, self.label, self.tb = store, seed, progress, label, tensorboard
        self._blas_limits = None
        if cfg.threads:  # before any network exists: MKL's QR in the orthogonal init depends on it
            torch.set_num_threads(cfg.threads)
            # numpy's BLAS too (the transport rewards' Sinkhorn): its spinning threads on busy cores
            # made a 200 x 200 Sinkhorn take 0.9 s instead of 0.02 s
            from threadpoolctl import threadpool_limits

            self._blas_limits = threadpool_limits(limits=cfg.threads, user_api="blas")
        self.device = resolve_device(cfg.device)
        self.generator = torch.Generator().manual_seed(seed + 1)  # replay indices; the updates' noise on the CPU
        self.update_generator = self.generator  # the updates' noise: on their device
        if self.device.type == "cuda":
            self.update_generator = torch.Generator(self.device).manual_seed(seed + 1)
        self.ppo = ppo
        if not method.learns:
            self.agent = None
        elif ppo is not None:
            if obs_encoder:
                raise ValueError("an observation encoder trains in the SAC update; PPO takes none")
            self.agent = PPOAgent(ppo, sac.gamma, method.actor_in_dim, method.actor_out_dim, train_env.obs_dim,
                                  actor=method.make_actor(sac))
        else:  # a method's own off-policy update (DIPO's), else SAC's
            self.agent = method.make_agent(sac)
            if self.agent is not None and obs_encoder:
                raise ValueError(f"{method.name} brings its own agent, which takes no observation encoder")
            if self.agent is None:
                self.agent = SACAgent(sac, method.actor_in_dim, method.actor_out_dim, train_env.obs_dim,
                                      method.critic_action_dim, actor=method.make_actor(sac),
                                      encoder=obs_encoder() if obs_encoder else None)
        self.acting_agent = self.agent  # what the method acts with: the agent, or its CPU copy
        if self.agent is not None and self.device.type != "cpu":
            self.acting_agent = copy.deepcopy(self.agent)
            self.agent.to(self.device)
            method.to(self.device)
        method.agent = self.acting_agent
        self._agent_update = None
        if self.agent is not None and ppo is None:
            self._agent_update = torch.compile(self.agent.update) if cfg.compile else self.agent.update
        self.buffer = None
        if method.learns:
            fields = {"obs": train_env.obs_dim, "next_obs": train_env.obs_dim, "actor_out": method.actor_out_dim,
                      "reward": 0, "terminated": 0, **method.extra_fields()}
            if sac.n_step > 1:
                fields["discount"] = 0
            capacity = sac.buffer_size or math.ceil(cfg.total_steps / method.chunk) + train_env.num_envs
            if ppo is not None:
                fields["episode_end"] = 0  # where GAE's recursion stops
                capacity = ppo.rollout * train_env.num_envs
            encoder = getattr(self.agent, "encoder", None)
            pixels = {"obs": encoder.pixel_start, "next_obs": encoder.pixel_start} if encoder is not None else {}
            self.buffer = ReplayBuffer(capacity, fields, self.device, pixels)
        self.offline = None
        if method.learns and (method.offline_ratio > 0 or method.pretrain_updates > 0):
            episodes = method.offline_transitions()
            self.offline = self._offline_buffer(fields, episodes) if episodes else None
        self.held: list[list[dict]] = [[] for _ in range(train_env.num_envs)]  # rows of episodes to relabel
        self._held_next_keys: tuple[str, ...] = ()
        self.n_step = (NStepReturns(sac.n_step, sac.gamma, train_env.num_envs)
                       if method.learns and sac.n_step > 1 and ppo is None else None)
        self.count = Counters(next_checkpoint=cfg.checkpoint_every, next_log=cfg.log_every)
        self.seconds = {"collect": 0.0, "update": 0.0, "eval": 0.0}
        self.base_seconds_offset = 0.0
        self.eval_rows: list[dict] = []
        self.train_rows: list[dict] = []
        self.obs: torch.Tensor | None = None
        self.window = self._new_window()
        self._wall_before = 0.0
        self._last_cut = -1
        if cfg.eval_worker_refusal():
            raise ValueError(cfg.eval_worker_refusal())
        if cfg.eval_worker and method.evaluation_steers_training:
            raise ValueError(f"eval_worker: {method.name}'s evaluations steer its training")
        self._worker: ForkedWorker | None = None  # the evaluations beside training (engine.eval_worker)
        self._awaiting: list[tuple[dict, str, float]] = []  # (row so far, policy, wall time sent) per evaluation

    def close(self) -> None:
        if self._worker is not None:
            self._worker.close()
        self.env.close()
        if self.eval_env is not self.env:
            self.eval_env.close()

    # ---- the loop -------------------------------------------------------------------------------
    def run(self) -> dict:
        resumed = self.resume()
        self._wall_start = time.perf_counter() - self._wall_before
        if not self.method.learns:
            return self._evaluate_frozen()
        if not resumed:
            self.obs = self.env.reset()
        c, total = self.count, self.cfg.total_steps
        if not c.pretrained:
            self.pretrain()
        while True:
            while c.next_eval <= min(c.env_steps, total):  # evaluate: every grid step reached
                self.evaluate_row(c.next_eval)
                c.next_eval = self._grid_after(c.next_eval)
            if c.env_steps >= total:
                break
            transition, next_keys, done, episodes = self.collect()
            self.store_transition(transition, next_keys, done)
            self._record_episodes(episodes)
            self.update()
            self.collect_evaluations(wait=False)
            if c.env_steps >= c.next_log:
                self.log_row()
                c.next_log += self.cfg.log_every
            if c.env_steps >= c.next_checkpoint:
                c.next_checkpoint += self.cfg.checkpoint_every  # before saving: a resumed run must not cut again
                self.checkpoint()
        # the final state; cut unless a checkpoint just did, so that an extension continues as
        # an uninterrupted run would (exactly so when total_steps is a multiple of checkpoint_every)
        self.checkpoint(cut=self._last_cut != c.env_steps)
        return self.summary()

    def _grid_after(self, step: int) -> int:
        nxt = step + self.cfg.eval_every
        return self.cfg.total_steps if step < self.cfg.total_steps < nxt else nxt

    def collect(self) -> tuple[dict[str, torch.Tensor], tuple[str, ...], torch.Tensor, list]:
        """One decision in every training env: (its transitions, which of their fields are at s',
        which envs' episodes ended, the finished episodes)."""
        c, method, env = self.count, self.method, self.env
        start = time.perf_counter()
        warm = method.random_warmup and self.ppo is None and len(self.buffer) < self.sac.learning_starts
        out = method.act(self.obs, WARMUP if warm else EXPLORE, c.decisions)
        n = env.num_envs
        obs0 = obs = self.obs
        reward = torch.zeros(n)
        terminated = torch.zeros(n, dtype=torch.bool)
        done = torch.zeros(n, dtype=torch.bool)
        final_obs = obs0.clone()
        episodes = []
        for j in range(method.chunk):
            active = ~done
            if j > 0:
                method.observe(obs, active)
            step = env.step(out.action[:, j], active.numpy() if j > 0 else None)
            c.env_steps += int(active.sum())
            reward += step.reward
            terminated |= step.terminated
            final_obs[active] = step.final_obs[active]
            done |= step.done & active
            episodes += step.episodes
            obs = step.obs
            if done.all():
                break
        self.obs = obs
        extras = method.after_decision(obs, final_obs, done)
        c.decisions += n
        c.pending += n
        self.seconds["collect"] += time.perf_counter() - start
        on_policy = {"episode_end": done.float()} if self.ppo is not None else {}
        return ({"obs": obs0, "next_obs": final_obs, "actor_out": out.actor_out,
                 "reward": method.reward_transform(reward + self.cfg.reward_shift), "terminated": terminated.float(),
                 **out.extras, **extras, **on_policy}, ("next_obs", "terminated", *extras), done, episodes)

    def store_transition(self, transition: dict, next_keys: tuple[str, ...], done: torch.Tensor) -> None:
        """Into the buffer: as they are, or as n-step rows once complete (``sac.n_step``), or, for
        a method that relabels whole episodes, held per env until each episode ends."""
        if self.method.relabels_episodes:
            self._held_next_keys = next_keys
            for i, held in enumerate(self.held):
                held.append({key: value[i] for key, value in transition.items()})
            for i in torch.nonzero(done).flatten().tolist():
                self._store_episode(i)
            return
        if self.n_step is not None:
            transition = self.n_step.push(transition, next_keys, done)
        if transition is not None:
            self.buffer.add(transition)

    def _store_episode(self, env: int) -> None:
        """Env ``env``'s held episode, relabelled by the method, into the buffer (n-step if set)."""
        held, self.held[env] = self.held[env], []
        if not held:
            return
        start = time.perf_counter()
        rows = self.method.relabel_episode({key: torch.stack([r[key] for r in held]) for key in held[0]})
        if self.sac.n_step > 1:
            rows = NStepReturns.of_episode(rows, self._held_next_keys, self.sac.n_step, self.sac.gamma)
        self.buffer.add(rows)
        self.seconds["collect"] += time.perf_counter() - start  # relabelling is part of collecting

    def _record_episodes(self, episodes: list) -> None:
        for ep in episodes:
            self.window.success.append(float(ep.success_once))
            self.window.returns.append(ep.episode_return)
            self.window.lengths.append(ep.length)

    def update(self) -> None:
        """The rounds of SAC updates that are due (none before learning starts), or PPO's update
        once its rollout is complete."""
        c, sac = self.count, self.sac
        if self.ppo is not None:
            if len(self.buffer) == self.buffer.capacity:
                self._ppo_update()
            return
        if len(self.buffer) < sac.learning_starts:
            c.pending %= sac.training_freq
            return
        while c.pending >= sac.training_freq:
            c.pending -= sac.training_freq
            self._update_round()

    def pretrain(self) -> None:
        """The method's offline phase (``pretrain_updates``): updates on offline batches alone
        before the first env step, so the step-0 evaluation is the pretrained policy. Long phases
        (Cal-QL's 20k updates, hours on a CPU) log and checkpoint every 5% of the way, without a
        cut (no episode has started), so a run killed there resumes where it was, exactly; a
        checkpoint at the end means a resumed run never repeats the phase."""
        c, total = self.count, self.method.pretrain_updates
        if total:
            every = max(1, total // 20)
            next_log = c.updates  # a resumed phase checkpointed where it last logged
            while c.updates < total:
                self._update_round(min(self.sac.updates_per_round, total - c.updates), pretraining=True)
                if c.updates >= next_log + every or c.updates == total:
                    next_log = c.updates
                    self.log_row({"offline_updates": c.updates, "offline_total": total})
                    if self.progress:
                        print(f"[{self.label}] offline phase: {c.updates}/{total} updates", file=sys.stderr,
                              flush=True)
                    if c.updates < total:
                        self.checkpoint(cut=False)
        c.pretrained = True
        if total:
            self.checkpoint()

    def _precision(self):
        """The updates' autocast context (``engine.precision``); fp32 adds none."""
        if self.cfg.precision == "bf16":
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def _update_round(self, updates: int | None = None, pretraining: bool = False) -> None:
        start = time.perf_counter()
        sums: dict[str, torch.Tensor] = {}
        actor = self.count.updates >= self.sac.critic_warmup
        every = self.sac.actor_every  # TD3's delayed actor: update u (0-based) steps it where (u + 1) % every == 0
        updates = updates or self.sac.updates_per_round
        with self._precision():
            for i in range(updates):
                if pretraining:
                    batch = (self.offline.sample(self.sac.batch_size, self.generator)
                             if self.offline is not None else None)
                    losses = self.method.pretrain_update(self.agent, batch, self.update_generator)
                else:
                    step_actor = actor and (every == 1 or (self.count.updates + i + 1) % every == 0)
                    losses = self._agent_update(self._sample(), self.method, self.update_generator, step_actor)
                for key, value in losses.items():
                    sums[key] = sums[key] + value if key in sums else value
        self._account(sums, updates, start)

    def _ppo_update(self) -> None:
        """PPO on the complete rollout, which then starts anew."""
        start = time.perf_counter()
        rows = {key: value[:len(self.buffer)] for key, value in self.buffer.data.items()}
        with self._precision():
            means, updates = self.agent.update(rows, self.env.num_envs, self.method, self.update_generator)
        self.buffer.pos = self.buffer.size = 0
        self._account({key: value * updates for key, value in means.items()}, updates, start)

    def _account(self, sums: dict[str, torch.Tensor], updates: int, start: float) -> None:
        """Count ``updates`` whose losses summed to ``sums`` (checked finite with one host sync),
        and refresh the acting copy of the networks where they learn on another device."""
        self.count.updates += updates
        self._refresh_acting_agent()
        if not bool(torch.isfinite(torch.stack([v.float() for v in sums.values()])).all()):
            raise Diverged(f"non-finite loss at env step {self.count.env_steps} (update {self.count.updates}): "
                           + ", ".join(f"{k} {float(v):.3g}" for k, v in sums.items() if k.endswith("loss")))
        self.window.updates += updates
        for key, value in sums.items():
            self.window.losses[key] = self.window.losses.get(key, 0.0) + value
        self.seconds["update"] += time.perf_counter() - start

    def _refresh_acting_agent(self) -> None:
        if self.acting_agent is not self.agent:
            self.acting_agent.load_state_dict(self.agent.state_dict())

    def _sample(self) -> dict[str, torch.Tensor]:
        """One update's batch: online rows, and the method's share of offline rows beside them."""
        size = self.sac.batch_size
        if self.offline is None:
            return self.buffer.sample(size, self.generator)
        n_offline = round(size * self.method.offline_ratio)
        online = self.buffer.sample(size - n_offline, self.generator)
        offline = self.offline.sample(n_offline, self.generator)
        return {key: torch.cat([online[key], offline[key]]) for key in online}

    def _offline_buffer(self, fields: dict[str, int], episodes: list[dict]) -> ReplayBuffer:
        """The method's offline episodes as rows of the online layout (every field, extras too),
        their rewards shifted, transformed and n-step summed alike, plus ``mc_return`` (the 1-step
        rows' discounted return to go of the transformed rewards, Cal-QL's calibration bound; only
        offline-only batches carry it). Not checkpointed: a resumed run rebuilds the same rows."""
        parts = []
        for episode in episodes:
            reward = self.method.reward_transform(episode["reward"] + self.cfg.reward_shift)
            episode = {**episode, "reward": reward,
                       "mc_return": mc_returns(reward, episode["terminated"], self.sac.gamma)}
            if self.sac.n_step > 1:  # the fields at s' (the extras named *_next too) come from the row bootstrapped from
                at_next = ("next_obs", "terminated", *(key for key in fields if key.endswith("_next")))
                episode = NStepReturns.of_episode(episode, at_next, self.sac.n_step, self.sac.gamma)
            parts.append(episode)
        missing = set(fields) - set(parts[0]) if parts else set()
        if missing or not parts:
            raise ValueError(f"offline transitions lack fields {sorted(missing) or sorted(fields)}")
        fields = {**fields, "mc_return": 0}
        rows = {key: torch.cat([p[key] for p in parts]) for key in fields}
        buffer = ReplayBuffer(len(rows["reward"]), fields, self.device)
        buffer.add(rows)
        return buffer

    def _cut_episodes(self) -> None:
        """End every training episode in progress as a truncation and start the next ones in
        renewed envs. The transitions already stored stay as they are: not terminated, with the
        true s' and the base action there, which is what a truncation bootstraps from."""
        done = torch.ones(self.env.num_envs, dtype=torch.bool)
        final_obs = self.obs
        if self.n_step is not None and (rows := self.n_step.flush()) is not None:
            self.buffer.add(rows)  # the cut ends their episodes: shorter sums, bootstrapped
        for env in range(len(self.held)):
            self._store_episode(env)  # relabelled as the truncated episodes they now are
        if self.ppo is not None and len(self.buffer):  # the rollout's last row of each env ends its episode
            self.buffer.data["episode_end"][len(self.buffer) - self.env.num_envs:len(self.buffer)] = 1.0
        for env in {id(self.env): self.env, id(self.eval_env): self.eval_env}.values():
            if env is self.eval_env and self._worker is not None:
                self._worker.submit(("renew",))  # the worker's evaluation envs are the ones in use
            else:
                env.renew()  # fresh simulators, as a resumed run has
        self.obs = self.env.restart(list(range(self.env.num_envs)))
        self.method.after_decision(self.obs, final_obs, done)
        self._last_cut = self.count.env_steps

    # ---- evaluation ---------------------------------------------------------------------------
    def evaluate(self, mode: str = EVAL, episodes: int | None = None) -> EvalResult:
        """Evaluate the method's current policy (``mode``: EVAL, EVAL_BASE or CURRICULUM)."""
        start = time.perf_counter()
        result = evaluate(self.eval_env, lambda o: self.method.eval_act(o, mode), self.method.reset_eval,
                          episodes or self.cfg.eval_episodes, seed=self.seed)
        self.seconds["eval"] += time.perf_counter() - start
        return result

    def evaluate_row(self, grid_step: int) -> None:
        """The reported evaluation at ``grid_step``: here, or with ``eval_worker`` in the forked
        evaluation worker while training goes on (its row is written when the result comes in)."""
        base_alone = grid_step == 0 and self.method.base_at_step0
        mode = EVAL_BASE if base_alone else EVAL
        c = self.count
        row = {"env_step": grid_step, "env_steps_actual": c.env_steps, "decisions": c.decisions, "updates": c.updates}
        policy = "base" if base_alone else "learned"
        if not self.cfg.eval_worker:  # (a method that does not learn never gets here: _evaluate_frozen)
            result, extra = self._evaluation(mode, grid_step)
            self._write_row(row, policy, self._wall(), result, extra)
            return
        if self._worker is None:  # forked at the first evaluation: its eval envs are the run's, unused so far
            self._worker = ForkedWorker(self._serve_evaluation)
        agent = self.acting_agent.state_dict() if self.acting_agent is not None else None
        self._worker.submit(("evaluate", mode, grid_step, agent, self.method.state_dict()))
        self._awaiting.append((row, policy, self._wall()))

    def _evaluation(self, mode: str, grid_step: int) -> tuple[EvalResult, dict]:
        result = self.evaluate(mode)
        return result, self.method.on_eval(result, grid_step, self.evaluate)

    def _serve_evaluation(self, request: tuple):
        """In the evaluation worker: evaluate the run's policy as it was when the request was
        sent (its weights and method state, as a resume restores them; the evaluation state,
        the base's histories and RNG, is the worker's own, carried from one evaluation to the
        next as in the run), or renew the evaluation envs as the run does at its checkpoints."""
        if request[0] == "renew":
            self.eval_env.renew()
            return None
        _, mode, grid_step, agent, method_state = request
        own = self.method.eval_state()
        self.method.load_state_dict(method_state)
        self.method.load_eval_state(own)
        if agent is not None:
            self.acting_agent.load_state_dict(agent)
        before = self.seconds["eval"]
        result, extra = self._evaluation(mode, grid_step)
        return result, extra, self.seconds["eval"] - before, self.method.eval_state()

    def collect_evaluations(self, wait: bool = True) -> None:
        """Write the rows of the worker's evaluations that are in (``wait``: of all of them)."""
        while self._worker is not None and self._worker.pending and (wait or self._worker.done()):
            reply = self._worker.reply()
            if reply is None:  # a renewal
                continue
            result, extra, seconds, eval_state = reply
            self.method.load_eval_state(eval_state)  # what the checkpoint saves
            self.seconds["eval"] += seconds
            row, policy, sent = self._awaiting.pop(0)
            started = max(sent, self.eval_rows[-1]["wall_time"] if self.eval_rows else 0.0)  # after the one before
            self._write_row(row, policy, started + seconds, result, extra)

    def _write_row(self, row: dict, policy: str, wall: float, result: EvalResult, extra: dict) -> None:
        row = {**row, "wall_time": round(wall, 2), "policy": policy, **result.metrics(), **extra}
        self.eval_rows.append(row)
        self.store.write_evals(self.eval_rows)
        self._tensorboard("eval", row["env_step"], {**result.metrics(), **extra})
        if self.progress:
            base = self.eval_rows[0]["success_once"]
            print(f"[{self.label}] step {row['env_step']}/{self.cfg.total_steps}: success {row['success_once']:.2f} "
                  f"(step 0: {base:.2f}), {self._sps():.0f} env-steps/s", file=sys.stderr, flush=True)

    def _evaluate_frozen(self) -> dict:
        """A method that does not learn: one evaluation of the base, recorded at every grid step."""
        result = self.evaluate(EVAL_BASE)
        step = 0
        while True:
            self.eval_rows.append({"env_step": step, "env_steps_actual": 0, "decisions": 0, "updates": 0,
                                   "wall_time": round(self._wall(), 2), "policy": "base", "evaluated_at": 0,
                                   **result.metrics()})
            if step >= self.cfg.total_steps:
                break
            step = self._grid_after(step)
        self.store.write_evals(self.eval_rows)
        return self.summary()

    # ---- metrics ------------------------------------------------------------------------------
    def _new_window(self) -> LogWindow:
        return LogWindow(env_steps=self.count.env_steps, seconds=dict(self.seconds))

    def _wall(self) -> float:
        return time.perf_counter() - self._wall_start

    def _sps(self) -> float:
        return self.count.env_steps / max(self.seconds["collect"] + self.seconds["update"], 1e-9)

    def base_seconds(self) -> float:
        return self.base_seconds_offset + self.method.base_seconds()

    def log_row(self, extra: dict[str, float] | None = None) -> None:
        w, c = self.window, self.count
        values: dict[str, float] = dict(extra or {})
        if w.success:
            values.update(train_success=sum(w.success) / len(w.success), train_return=sum(w.returns) / len(w.returns),
                          train_length=sum(w.lengths) / len(w.lengths), train_episodes=len(w.success))
        if w.updates:
            values.update({k: float(v) / w.updates for k, v in w.losses.items()})
        spent = {k: self.seconds[k] - w.seconds.get(k, 0.0) for k in self.seconds}
        values.update(sps=(c.env_steps - w.env_steps) / max(spent["collect"] + spent["update"], 1e-9),
                      collect_seconds=self.seconds["collect"], update_seconds=self.seconds["update"],
                      eval_seconds=self.seconds["eval"], base_seconds=self.base_seconds(),
                      updates=c.updates, buffer_size=len(self.buffer), **self.method.train_metrics())
        wall = round(self._wall(), 2)
        self.train_rows += [{"env_step": c.env_steps, "wall_time": wall, "key": k, "value": v}
                            for k, v in values.items()]
        self.store.write_train(self.train_rows)
        self._tensorboard("train", c.env_steps, values)
        self.window = self._new_window()

    def _tensorboard(self, section: str, step: int, values: dict) -> None:
        if self.tb is not None:
            for key, value in values.items():
                self.tb.add_scalar(f"{section}/{key}", float(value), step)
            self.tb.flush()

    def summary(self) -> dict:
        evals = self.eval_rows
        return {"status": "done", "env_steps": self.count.env_steps, "updates": self.count.updates,
                "base_success": evals[0]["success_once"] if evals else None,
                "final_success": evals[-1]["success_once"] if evals else None,
                "best_success": max(r["success_once"] for r in evals) if evals else None,
                "wall_time": round(self._wall(), 1), "env_steps_per_s": round(self._sps(), 1),
                "device": str(self.device),
                "seconds": {k: round(v, 1) for k, v in self.seconds.items()} | {"base": round(self.base_seconds(), 1)}}

    # ---- checkpoints --------------------------------------------------------------------------
    def checkpoint(self, cut: bool = True) -> None:
        """Cut the training episodes (a resume restarts them) and save everything a resume needs."""
        self.collect_evaluations()  # their rows and the evaluation state belong in the checkpoint
        if cut:
            self._cut_episodes()
        agent = self.agent
        self.store.save_checkpoint({
            "format": CHECKPOINT_FORMAT,
            "counters": dataclasses.asdict(self.count),
            "seconds": dict(self.seconds), "base_seconds": self.base_seconds(), "wall": self._wall(),
            "agent": agent.state_dict() if agent else None,
            "optimizers": {n: o.state_dict() for n, o in agent.optimizers().items()} if agent else None,
            "method": self.method.state_dict(),
            "rng": {"engine": self.generator.get_state(), "method": self.method.generator.get_state(),
                    "torch": torch.get_rng_state(),
                    **({"update": self.update_generator.get_state()} if self.update_generator is not self.generator
                       else {})},
            "env": self.env.state_dict(), "obs": self.obs,
            "buffer": self.buffer.state_dict() if self.buffer is not None and self.cfg.save_buffer else None,
            "eval_rows": self.eval_rows, "train_rows": self.train_rows,
            "log_window": dataclasses.asdict(self.window),
        })

    def resume(self) -> bool:
        """Restore the last checkpoint, if there is one, and rewrite the metrics from it (which
        also repairs damaged metric files)."""
        state = self.store.load_checkpoint()
        if state is None:
            return False
        if state.get("format") == 1:  # before the log window was a record
            old = state["log_window"]
            state["log_window"] = {"env_steps": old["env_steps"], "seconds": old["seconds"], "success": old["success"],
                                   "returns": old["return"], "lengths": old["length"], "losses": old["losses"],
                                   "updates": old["updates"]}
        elif state.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"checkpoint format {state.get('format')} is not {CHECKPOINT_FORMAT}")
        if state["buffer"] is None and self.method.learns:
            print(f"[{self.label}] checkpoint has no replay buffer: resuming with an empty one "
                  "(not identical to an uninterrupted run)", file=sys.stderr)
        self.count = Counters(**state["counters"])
        self._last_cut = self.count.env_steps
        self.seconds = dict(state["seconds"])
        self.base_seconds_offset = state["base_seconds"]
        self._wall_before = state["wall"]
        if self.agent is not None:
            self.agent.load_state_dict(state["agent"])
            optimizers = self.agent.optimizers()
            for name, opt_state in state["optimizers"].items():
                optimizers[name].load_state_dict(opt_state)
            self._refresh_acting_agent()
        self.method.load_state_dict(state["method"])
        self.generator.set_state(state["rng"]["engine"])
        self.method.generator.set_state(state["rng"]["method"])
        torch.set_rng_state(state["rng"]["torch"])
        if self.update_generator is not self.generator and "update" in state["rng"]:
            self.update_generator.set_state(state["rng"]["update"])
        self.env.load_state_dict(state["env"])
        if state["buffer"] is not None:
            self.buffer.load_state_dict(state["buffer"])
        self.eval_rows, self.train_rows = state["eval_rows"], state["train_rows"]
        self.window = LogWindow(**state["log_window"])
        self._extend_grid()
        if self.eval_rows:
            self.store.write_evals(self.eval_rows)
        if self.train_rows:
            self.store.write_train(self.train_rows)
        # The checkpoint was taken right after every env began a new episode: begin them again.
        self.obs = self.env.reset_envs(list(range(self.env.num_envs)), self.env.current_seeds)
        if state["obs"] is not None and not torch.allclose(self.obs, state["obs"], atol=1e-5):
            print(f"[{self.label}] warning: restarted envs do not reproduce the checkpoint's observations; "
                  "the resumed run may differ from an uninterrupted one", file=sys.stderr)
        return True

    def _extend_grid(self) -> None:
        """A finished run given more steps: its next evaluation and checkpoint follow the new budget."""
        c, last = self.count, self.eval_rows[-1]["env_step"] if self.eval_rows else -1
        if c.env_steps < self.cfg.total_steps and last < self.cfg.total_steps < c.next_eval:
            c.next_eval = self.cfg.total_steps
        while c.next_checkpoint <= c.env_steps:
            c.next_checkpoint += self.cfg.checkpoint_every

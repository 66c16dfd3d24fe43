"""The env factory: N parallel envs of a task behind one batched, torch-facing interface.

Every task, whatever its simulator, is seen through the same contract:
- reward is sparse, 1.0 on a step where the task reports success and 0.0 otherwise;
- an episode ends at first success (the paper's setting) unless ``terminate_on_success`` is off,
  and is truncated at the task's horizon;
- a finished env is reset in the same ``step`` call (its true last observation is returned in
  ``final_obs``, so learners can bootstrap through truncation);
- every finished episode is reported with both "success at any step" and "success at the end".

Seeding is deterministic: episode k of env i starts from a seed derived from (seed, i, k), so
the same seed gives the same episodes regardless of how the envs are stepped.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from functools import partial

import gymnasium as gym
import numpy as np
import torch

from tasks.errors import BenchError
from tasks.registry import TaskSpec, get_task, gym_id, suite_module
from tasks.workers import LocalEnvs, WorkerEnvs

# engine.sim_backend: one simulator per env (any task), or ManiSkill's batched scene
# (``tasks.maniskill_batch``) on the GPU, or on the CPU with one env (the GPU path's code, testable anywhere)
SIM_BACKENDS = {"cpu": None, "gpu": "physx_cuda", "cpu_batched": "physx_cpu"}


@dataclass(frozen=True)
class EpisodeResult:
    """One finished episode.

    Args:
        env_index: which of the N envs ran it.
        seed: the seed its reset used.
        success_once: the task reported success at some step.
        success_at_end: the task reported success at the last step.
        episode_return: sum of sparse rewards.
        length: simulator steps.
        truncated: ended by the horizon rather than by success.
    """

    env_index: int
    seed: int
    success_once: bool
    success_at_end: bool
    episode_return: float
    length: int
    truncated: bool

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass
class StepResult:
    """What ``VecTaskEnv.step`` returns; tensors are batched over envs (first dim N).

    ``obs`` is the observation to act on next (already reset for finished envs);
    ``final_obs`` equals ``obs`` except for finished envs, where it is the episode's last one.
    """

    obs: torch.Tensor
    reward: torch.Tensor
    terminated: torch.Tensor
    truncated: torch.Tensor
    success: torch.Tensor
    final_obs: torch.Tensor
    episodes: list[EpisodeResult]

    @property
    def done(self) -> torch.Tensor:
        return self.terminated | self.truncated


class EpisodeTally:
    """One env's episode bookkeeping under the contract: sparse success reward, the end at first
    success (unless ``terminate_on_success`` is off) or at the horizon, and the episode record.
    ``TaskEnv`` keeps one; a batched simulator (``tasks.maniskill_batch``) one per env."""

    def __init__(self, horizon: int, terminate_on_success: bool = True):
        self.horizon, self.terminate_on_success = horizon, terminate_on_success
        self.reset()

    def reset(self) -> None:
        self.t, self.success_once, self.episode_return = 0, False, 0.0

    def step(self, success: bool) -> tuple[float, bool, bool, dict]:
        """(reward, terminated, truncated, info with ``success``, ``success_once`` and, at the
        episode's end, ``episode``) of one step whose task reported ``success``."""
        self.t += 1
        self.success_once |= success
        reward = float(success)
        self.episode_return += reward
        terminated = success and self.terminate_on_success
        truncated = not terminated and self.t >= self.horizon
        info = {"success": success, "success_once": self.success_once}
        if terminated or truncated:
            info["episode"] = dict(success_once=self.success_once, success_at_end=success,
                                   episode_return=self.episode_return, length=self.t, truncated=truncated)
        return reward, terminated, truncated, info


def episode_seed(seed: int, env_index: int, episode: int) -> int:
    """A well-mixed 31-bit seed for episode ``episode`` of env ``env_index`` under ``seed``."""
    return int(np.random.SeedSequence([seed, env_index, episode]).generate_state(1)[0] >> 1)


class TaskEnv(gym.Env):
    """One env of a task with the project's episode contract: a plain gymnasium env.

    It owns its simulator env instead of wrapping it, so that it is itself ``env.unwrapped``
    and gymnasium's checker judges it: ManiSkill's own env (batched torch tensors, its own
    RNGs, ``_np_random`` never set) fails ``check_env``'s seeding checks, this one passes.
    Registered with gymnasium as ``bench/<Name>-v0`` (``tasks.registry.gym_id``).

    Args:
        task: a registry id (or spec).
        terminate_on_success: end episodes at first success (the paper's setting).
        model_split: object variants, for tasks that have them ("target", "source", "all").
        obs_mode: ``state`` (the task's vector), or ``rgb`` where the suite renders: a dict of
            ``state`` and ``rgb`` (the frame after the step, uint8 H x W x 3, several cameras side
            by side: the suite's ``IMAGE_SHAPE`` and ``CAMERAS``).
    """

    metadata = {"render_modes": []}

    def __init__(self, task: str | TaskSpec, terminate_on_success: bool = True,
                 model_split: str = "target", obs_mode: str = "state"):
        self.task = get_task(task) if isinstance(task, str) else task
        self.horizon = self.task.horizon
        self.terminate_on_success = terminate_on_success
        self.suite = suite_module(self.task.suite)
        modes = self.task.obs_modes
        if obs_mode not in modes:
            raise BenchError(f"{self.task.id}: obs_mode {obs_mode!r} is not available; choose {', '.join(modes)}")
        self.obs_mode = obs_mode
        self.sim = self.suite.make_env(self.task, model_split=model_split, obs_mode=obs_mode)
        # Observations are float32 whatever the simulator's dtype (Adroit's is float64).
        state = gym.spaces.Box(-np.inf, np.inf, (self.task.obs_dim,), np.float32)
        self.observation_space = state
        if obs_mode == "rgb":
            self.observation_space = gym.spaces.Dict(
                {"state": state, "rgb": gym.spaces.Box(0, 255, self.suite.IMAGE_SHAPE, np.uint8)})
        self.action_space = self.sim.action_space
        self._tally = EpisodeTally(self.horizon, terminate_on_success)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is None:
            # Unseeded resets follow our RNG, so they repeat after reset(seed) on every simulator.
            seed = int(self.np_random.integers(2**31))
        obs, info = self.sim.reset(seed=seed, options=options)
        self._tally.reset()
        return self._observe(obs), dict(info)

    def _observe(self, obs):
        # A copy: the simulator may hand out the same buffer at every step.
        if self.obs_mode == "state":
            return np.array(obs, dtype=np.float32)
        state, frame = self.suite.split_obs(self.sim, obs)
        return {"state": np.array(state, dtype=np.float32), "rgb": np.array(frame, dtype=np.uint8)}

    def step(self, action):
        obs, _, _, _, info = self.sim.step(action)
        reward, terminated, truncated, contract = self._tally.step(bool(info["success"]))
        info = dict(info, **contract)
        return self._observe(obs), reward, terminated, truncated, info

    def close(self) -> None:
        if self.sim is not None:  # closing twice is allowed
            self.sim.close()
            self.sim = None


SparseSuccessEnv = TaskEnv  # its former name


class VecTaskEnv:
    """N envs of one task, with torch tensors in and out; their simulators step in this process,
    in worker processes (``tasks.workers``) or in one batched ManiSkill scene
    (``tasks.maniskill_batch``), with the same results (the GPU's physics aside).

    Args:
        spec: the task.
        envs: single envs from ``make_env`` (``TaskEnv``s), or a pool that holds them
            (``tasks.workers.WorkerEnvs``, ``tasks.maniskill_batch.ManiSkillBatch``).
        seed: the run's seed; episode seeds derive from it (``episode_seed``).
        make: builds one more such env (``renew`` rebuilds the simulators with it).
        encoder: for image observations: (states (k, D), frames (k, H, W, 3) uint8) -> (k, out_dim)
            float32, with an ``out_dim`` attribute (a base's frozen image encoder, say); the envs'
            observations are then its output, so everything downstream sees flat vectors, and a
            replay buffer stores embeddings, not images, as the paper's authors do.
    """

    def __init__(self, spec: TaskSpec, envs: list[gym.Env] | WorkerEnvs, seed: int,
                 make: Callable[[], gym.Env] | None = None, encoder: Callable | None = None):
        self.spec = spec
        self._pool = LocalEnvs(make, envs) if isinstance(envs, list) else envs
        self.seed = seed
        self.num_envs = len(self._pool)
        self.encoder = encoder
        self.obs_dim = spec.obs_dim if encoder is None else int(encoder.out_dim)
        self.act_dim = spec.act_dim
        self.horizon = spec.horizon
        self.autoreset = True  # off for evaluation, which resets envs with its own seeds
        self.episode_counts = [0] * self.num_envs
        self.current_seeds = [0] * self.num_envs
        self._obs = np.zeros((self.num_envs, self.obs_dim), dtype=np.float32)

    @property
    def envs(self) -> list[gym.Env]:
        """The simulators, where they live in this process."""
        if not isinstance(self._pool, LocalEnvs):
            raise AttributeError("these envs live in worker processes")
        return self._pool.envs

    def _reset_some(self, indices: list[int], seeds: list[int] | None = None) -> None:
        """New episodes in envs ``indices``: with ``seeds``, or the next of each env's sequence."""
        if seeds is None:
            seeds = []
            for i in indices:
                seeds.append(episode_seed(self.seed, i, self.episode_counts[i]))
                self.episode_counts[i] += 1
        if indices:
            self._obs[indices] = self._flat(self._pool.reset(indices, seeds))
        for i, seed in zip(indices, seeds, strict=True):
            self.current_seeds[i] = int(seed)

    def _flat(self, observations: list) -> np.ndarray:
        """(k, obs_dim) float32 from the simulators' observations (vectors, or encoded images)."""
        if self.encoder is None:
            rows = np.stack(observations)
            if rows.shape[1:] != (self.obs_dim,):
                raise BenchError(f"{self.spec.id}: env returned obs of shape {rows.shape[1:]}, "
                                 f"the registry says ({self.obs_dim},)")
            return rows
        rows = np.asarray(self.encoder(np.stack([o["state"] for o in observations]),
                                       np.stack([o["rgb"] for o in observations])), dtype=np.float32)
        if rows.shape != (len(observations), self.obs_dim):
            raise BenchError(f"the observation encoder returned {rows.shape}, expected ({len(observations)}, "
                             f"{self.obs_dim})")
        return rows

    def reset(self) -> torch.Tensor:
        """Start a new episode in every env (seeds continue the deterministic sequence)."""
        self._reset_some(list(range(self.num_envs)))
        return torch.from_numpy(self._obs.copy())

    def reset_envs(self, indices: list[int], seeds: list[int]) -> torch.Tensor:
        """Reset chosen envs with explicit seeds (fixed evaluation seeds); returns all obs."""
        self._reset_some(list(indices), [int(s) for s in seeds])
        return torch.from_numpy(self._obs.copy())

    def step(self, actions: torch.Tensor | np.ndarray, active: np.ndarray | None = None) -> StepResult:
        """Step every env (or only those with ``active[i]``; the others keep their state)."""
        actions = np.asarray(actions.detach().cpu() if torch.is_tensor(actions) else actions,
                             dtype=np.float32)
        if actions.shape != (self.num_envs, self.act_dim):
            raise ValueError(f"actions must have shape {(self.num_envs, self.act_dim)}, got {actions.shape}")
        actions = np.clip(actions, -1.0, 1.0)
        n = self.num_envs
        reward, success = np.zeros(n, np.float32), np.zeros(n, bool)
        terminated, truncated = np.zeros(n, bool), np.zeros(n, bool)
        final_obs = self._obs.copy()
        episodes, ended = [], []
        stepping = [i for i in range(n) if active is None or active[i]]
        results = self._pool.step(stepping, actions) if stepping else []
        if stepping:
            final_obs[stepping] = self._obs[stepping] = self._flat([r[0] for r in results])
        for i, (_, reward[i], terminated[i], truncated[i], info) in zip(stepping, results, strict=True):
            success[i] = info["success"]
            if terminated[i] or truncated[i]:
                episodes.append(EpisodeResult(env_index=i, seed=self.current_seeds[i], **info["episode"]))
                ended.append(i)
        if self.autoreset and ended:
            self._reset_some(ended)
        return StepResult(
            obs=torch.from_numpy(self._obs.copy()), reward=torch.from_numpy(reward),
            terminated=torch.from_numpy(terminated), truncated=torch.from_numpy(truncated),
            success=torch.from_numpy(success), final_obs=torch.from_numpy(final_obs),
            episodes=episodes,
        )

    def restart(self, indices: list[int]) -> torch.Tensor:
        """End the chosen envs' episodes unreported and begin their next ones (the seed
        sequence continues); returns all obs."""
        self._reset_some(list(indices))
        return torch.from_numpy(self._obs.copy())

    def renew(self) -> None:
        """Replace every env by a freshly built one (episode counters and seeds are kept). A
        reused simulator carries internal state across ``reset(seed)`` (measured on ManiSkill:
        float-level drift against a fresh one), so the engine renews its envs at every
        checkpoint and an uninterrupted run continues exactly as a resumed one does."""
        self._pool.renew()

    def state_dict(self) -> dict:
        """Episode counters and the seeds of the episodes running now, enough to continue the
        seed sequence after a restart (``reset_envs(range(N), current_seeds)`` restarts them)."""
        return {"seed": self.seed, "episode_counts": list(self.episode_counts),
                "current_seeds": list(self.current_seeds)}

    def load_state_dict(self, state: dict) -> None:
        self.seed, self.episode_counts = state["seed"], list(state["episode_counts"])
        self.current_seeds = list(state.get("current_seeds", self.current_seeds))

    def close(self) -> None:
        self._pool.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def make_env(task: str | TaskSpec, terminate_on_success: bool = True,
             model_split: str = "target", obs_mode: str = "state") -> gym.Env:
    """One env of ``task`` with the project's episode contract, exactly as
    ``gym.make(gym_id(task), ...)`` gives it (a ``TaskEnv`` inside gymnasium's standard wrappers)."""
    spec = get_task(task) if isinstance(task, str) else task
    if get_task(spec.id) is not spec:  # a spec the registry does not hold: no gymnasium id
        return TaskEnv(spec, terminate_on_success, model_split, obs_mode)
    return gym.make(gym_id(spec), terminate_on_success=terminate_on_success, model_split=model_split,
                    obs_mode=obs_mode)


def make_vec_env(task: str | TaskSpec, num_envs: int, seed: int, terminate_on_success: bool = True,
                 model_split: str = "target", workers: int = 0, obs_mode: str = "state",
                 encoder: Callable | None = None, sim_backend: str = "cpu") -> VecTaskEnv:
    """N parallel envs of ``task``, seeded deterministically from ``seed``.

    Args:
        task: a registry id or spec.
        num_envs: how many envs.
        seed: the run's seed.
        terminate_on_success: end episodes at first success (the paper's setting).
        model_split: object variants, for tasks that have them: "target" (held-out objects,
            online refinement), "source" (the demonstrations' objects) or "all".
        workers: 0 steps the simulators in this process; W > 0 in W worker processes (same
            results, stepped at the same time).
        obs_mode / encoder: image observations (``TaskEnv``'s ``obs_mode``) turned into flat ones by
            ``encoder`` (``VecTaskEnv``), which ``rgb`` needs.
        sim_backend: ``cpu`` (one simulator per env), ``gpu`` (ManiSkill tasks: all envs in one
            scene of ManiSkill's GPU simulation), ``cpu_batched`` (the same code on ManiSkill's CPU
            simulation, one env).
    """
    if num_envs < 1:
        raise BenchError(f"num_envs must be >= 1, got {num_envs}")
    if sim_backend not in SIM_BACKENDS:
        raise BenchError(f"sim backend must be one of {', '.join(SIM_BACKENDS)}, got {sim_backend!r}")
    if (obs_mode == "state") != (encoder is None):
        raise BenchError(f"obs_mode {obs_mode!r} with{'out' if encoder is None else ''} an encoder: image "
                         "observations reach the engine only as an encoder's vectors, state ones as they are")
    if workers < 0:
        raise BenchError(f"env workers must be >= 0, got {workers}")
    spec = get_task(task) if isinstance(task, str) else task
    if SIM_BACKENDS[sim_backend]:
        if workers or obs_mode != "state":
            raise BenchError(f"sim backend {sim_backend} steps one batched scene: state observations, no env workers")
        from tasks.maniskill_batch import ManiSkillBatch

        return VecTaskEnv(spec, ManiSkillBatch(spec, num_envs, SIM_BACKENDS[sim_backend], terminate_on_success,
                                               model_split), seed)
    if workers:
        if get_task(spec.id) is not spec:
            raise BenchError(f"{spec.id}: env workers build envs from the task registry; this spec is not in it")
        return VecTaskEnv(spec, WorkerEnvs(partial(make_env, spec.id, terminate_on_success, model_split, obs_mode),
                                           num_envs, workers), seed, encoder=encoder)

    def make() -> gym.Env:
        return make_env(spec, terminate_on_success, model_split, obs_mode)

    return VecTaskEnv(spec, [make() for _ in range(num_envs)], seed, make, encoder)

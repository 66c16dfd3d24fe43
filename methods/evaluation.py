"""The evaluation protocol every method shares: fixed seeds, exactly E episodes.

Episode j of an evaluation always starts from seed ``eval_seeds(seed, E)[j]``, whichever env
runs it; envs that finish while seeds remain take the next one, the rest wait. So every
evaluation of every method sees the same E initial states, and short successful episodes are
not over-sampled (the bias of "the first E episodes to finish").
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from tasks.envs import EpisodeResult, VecTaskEnv, episode_seed

EVAL_STREAM = 1_000_003  # a stream of episode seeds no training env index reaches


def eval_seeds(seed: int, episodes: int) -> list[int]:
    return [episode_seed(seed, EVAL_STREAM, j) for j in range(episodes)]


@dataclass
class EvalResult:
    episodes: list[EpisodeResult]

    @property
    def success_once(self) -> float:
        return float(np.mean([e.success_once for e in self.episodes]))

    @property
    def success_at_end(self) -> float:
        return float(np.mean([e.success_at_end for e in self.episodes]))

    @property
    def mean_return(self) -> float:
        return float(np.mean([e.episode_return for e in self.episodes]))

    @property
    def mean_length(self) -> float:
        return float(np.mean([e.length for e in self.episodes]))

    def successful_lengths(self) -> list[int]:
        return [e.length for e in self.episodes if e.success_once]

    def metrics(self) -> dict[str, float]:
        return {"success_once": self.success_once, "success_at_end": self.success_at_end,
                "return": self.mean_return, "length": self.mean_length, "episodes": len(self.episodes)}


def evaluate(env: VecTaskEnv, act: Callable[[torch.Tensor], torch.Tensor],
             on_reset: Callable[[torch.Tensor], None], episodes: int, seed: int) -> EvalResult:
    """Run exactly ``episodes`` episodes with fixed seeds.

    Args:
        env: the evaluation envs (their auto-reset is switched off while this runs).
        act: observations (N, D) -> actions (N, A); called every step for all envs.
        on_reset: told which envs started a new episode (a bool mask), before ``act`` sees them.
        episodes: how many episodes.
        seed: picks the fixed evaluation seeds.
    """
    seeds = eval_seeds(seed, episodes)
    n = env.num_envs
    results: dict[int, EpisodeResult] = {}
    episode_of = [-1] * n  # which evaluation episode each env is running
    next_episode = 0
    active = np.zeros(n, dtype=bool)
    autoreset, env.autoreset = env.autoreset, False
    try:
        starting = list(range(min(n, episodes)))
        obs = env.reset_envs(starting, seeds[:len(starting)])
        for i in starting:
            episode_of[i], active[i] = i, True
        next_episode = len(starting)
        on_reset(torch.from_numpy(active.copy()))
        while active.any():
            step = env.step(act(obs), active)
            obs = step.obs
            restarted = np.zeros(n, dtype=bool)
            for ep in step.episodes:
                i = ep.env_index
                results[episode_of[i]] = ep
                if next_episode < episodes:
                    obs = env.reset_envs([i], [seeds[next_episode]])
                    episode_of[i], next_episode = next_episode, next_episode + 1
                    restarted[i] = True
                else:
                    active[i] = False
            if restarted.any():
                on_reset(torch.from_numpy(restarted))
    finally:
        env.autoreset = autoreset
    return EvalResult([results[j] for j in range(episodes)])

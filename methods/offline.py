"""Demonstrations as offline transitions for the SAC core (RLPD's symmetric sampling).

Each demo becomes the rows an online episode taking the same actions would have stored: the
sparse reward is 1 at the first step whose next observation succeeds, and that step ends the
episode as terminated (the envs end episodes at first success), so the steps after it are
dropped. A demo that never succeeds ends as a truncation, which SAC bootstraps through; without
its final observation its last step has no s' and is dropped. Success comes from the demo's
own per-step record, else from the task's test on observations (``TaskSpec.success_from_obs``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from methods.method import Method
from tasks.dataset import DemoDataset
from tasks.errors import BenchError
from tasks.registry import TaskSpec


@dataclass
class DemoOptions:
    """Args:
    num_demos: demonstrations used (None: all of a file; generated demos: as many as base training
        uses, 100 for the quick profile).
    """

    num_demos: int | None = None

    def __post_init__(self):
        if self.num_demos is not None and self.num_demos < 1:
            raise ValueError(f"num_demos must be >= 1, got {self.num_demos}")


@dataclass
class OfflineOptions(DemoOptions):
    """Args:
    offline_ratio: share of each (online) update batch drawn from the demonstrations (RLPD and
        Cal-QL: 0.5).
    """

    offline_ratio: float = 0.5

    def __post_init__(self):
        super().__post_init__()
        if not 0 < self.offline_ratio < 1:
            raise ValueError(f"offline_ratio must be in (0, 1), got {self.offline_ratio}")


def method_demos(method: Method) -> DemoDataset:
    """The demonstrations ``method`` learns from: its context's, the first ``cfg.num_demos``."""
    ctx, num = method.ctx, method.cfg.num_demos
    if ctx.demos is None:
        raise BenchError(f"{method.name} needs demonstrations, and this run has no demo source")
    dataset = ctx.demos(num)
    if num is not None:
        if num > dataset.num_episodes:
            raise BenchError(f"method.num_demos={num} but the demonstrations hold {dataset.num_episodes} episodes")
        dataset = DemoDataset(dataset.episodes[:num], dataset.meta)
    return dataset


class OfflineMethod(Method):
    """A method that mixes the task's demos, as transitions, into its batches (``cfg``:
    ``OfflineOptions``); RLPD and Cal-QL. ``demo_rows`` adds what the method's buffer stores
    besides (``methods.finetune.BaseActorMethod``: the actor's input windows)."""

    def __init__(self, cfg: OfflineOptions, ctx):
        super().__init__(cfg, ctx)
        self.demo_summary: dict = {}

    @property
    def offline_ratio(self) -> float:
        return self.cfg.offline_ratio

    def offline_transitions(self):
        episodes = demo_transitions(method_demos(self), self.spec)
        self.demo_summary = summary(episodes)
        return [self.demo_rows(e) for e in episodes]

    def demo_rows(self, episode: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return episode


def demo_transitions(dataset: DemoDataset, spec: TaskSpec) -> list[dict[str, torch.Tensor]]:
    """One dict per demo: ``obs``, ``next_obs``, ``actor_out`` (the action, clipped to [-1, 1]),
    ``reward`` ({0, 1}, unshifted) and ``terminated``, each with one row per kept step."""
    episodes = []
    for i, ep in enumerate(dataset.episodes):
        obs = np.asarray(ep.observations, np.float32)
        if ep.final_observation is not None:
            next_obs = np.concatenate([obs[1:], np.asarray(ep.final_observation, np.float32)[None]])
        else:
            next_obs = obs[1:]
        steps = len(next_obs)
        if ep.success is not None:
            success = np.asarray(ep.success[:steps], bool)
        elif spec.success_from_obs is not None:
            success = np.asarray(spec.success_from_obs(next_obs), bool)
        else:
            raise BenchError(f"demo {i} records no per-step success and {spec.id} has no success test on "
                             "observations: offline transitions need success labels")
        hits = np.flatnonzero(success)
        steps = int(hits[0]) + 1 if len(hits) else steps
        if steps == 0:
            continue
        episodes.append({
            "obs": torch.from_numpy(obs[:steps]),
            "next_obs": torch.from_numpy(next_obs[:steps]),
            "actor_out": torch.from_numpy(np.clip(np.asarray(ep.actions[:steps], np.float32), -1, 1)),
            "reward": torch.from_numpy(success[:steps].astype(np.float32)),
            "terminated": torch.from_numpy(success[:steps].astype(np.float32)),
        })
    if not episodes:
        raise BenchError("the demonstrations hold no transitions")
    return episodes


def summary(episodes: list[dict[str, torch.Tensor]]) -> dict:
    """Counts recorded in run.json."""
    return {"episodes": len(episodes), "transitions": sum(len(e["reward"]) for e in episodes),
            "successful": sum(int(e["terminated"][-1] > 0) for e in episodes)}


def mc_returns(reward: torch.Tensor, terminated: torch.Tensor, gamma: float) -> torch.Tensor:
    """Discounted return to go of each step of one episode (Cal-QL's ``G``): summed backwards from
    the end, except for an episode that never succeeds under a constant sparse reward, whose
    value is that reward forever, r / (1 - gamma) (as Cal-QL labels failed sparse-reward demos)."""
    if not bool(terminated[-1]) and bool((reward == reward[0]).all()):
        return torch.full_like(reward, float(reward[0]) / (1 - gamma))
    out, after = torch.empty_like(reward), 0.0
    for t in range(len(reward) - 1, -1, -1):
        after = float(reward[t]) + gamma * after * (1 - float(terminated[t]))
        out[t] = after
    return out

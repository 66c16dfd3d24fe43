"""Optimal-transport rewards against demonstrations (ROT and FISH; methods_spec section 8).

When a training episode ends, each of its frames (its observations and the last next one) is
rewarded -sum_j P_ij C_ij, with C the cosine cost between its features and a demo's, P
Sinkhorn's plan between the two uniform distributions (POT; ROT's fixed number of iterations;
in float64 exp(-C / 0.01) >= 1e-87 needs no log domain), against the demo whose total reward is
largest; the transition into a frame gets that frame's reward, times a scale s fixed by the first
episode to 10 / |its total| (ROT's auto scale) unless given. Features come from ``encode``
((T, D) observations -> (T, F)): ROT's target copy of its critic's trunk, FISH's frozen base
representation; by default observations z-scored with the demos' statistics.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from methods.offline import DemoOptions
from tasks.dataset import DemoDataset


@dataclass
class OTOptions(DemoOptions):
    """Args:
    sinkhorn_epsilon: entropic regularisation of the transport plan (ROT, FISH: 0.01).
    sinkhorn_iters: Sinkhorn iterations (ROT, FISH: 100).
    reward_scale: s in r = -s * cost (None: 10 / |total| of the first episode, ROT's auto scale).
    """

    sinkhorn_epsilon: float = 0.01
    sinkhorn_iters: int = 100
    reward_scale: float | None = None

    def __post_init__(self):
        super().__post_init__()
        if self.sinkhorn_epsilon <= 0 or self.sinkhorn_iters < 1:
            raise ValueError("sinkhorn_epsilon must be > 0 and sinkhorn_iters >= 1")
        if self.reward_scale is not None and self.reward_scale <= 0:
            raise ValueError(f"reward_scale must be > 0, got {self.reward_scale}")


class OTRewarder:
    def __init__(self, dataset: DemoDataset, epsilon: float = 0.01, iters: int = 100, scale: float | None = None,
                 encode=None):
        stats = dataset.stats
        self.obs_mean = stats.obs_mean.astype(np.float64)
        self.obs_std = np.maximum(stats.obs_std, 1e-6).astype(np.float64)
        self.demo_frames = [np.concatenate([e.observations, e.final_observation[None]])
                            if e.final_observation is not None else e.observations for e in dataset.episodes]
        self.epsilon, self.iters, self.scale = epsilon, iters, scale
        self.set_encoder(encode)

    def set_encoder(self, encode) -> None:
        """Use ``encode`` for features from now on (None: z-scored observations); the demos'
        features are recomputed, earlier episodes keep the rewards they got."""
        self.encode = encode
        self.demos = [self._unit(frames) for frames in self.demo_frames]

    def _unit(self, obs: np.ndarray) -> np.ndarray:
        if self.encode is None:
            x = (np.asarray(obs, np.float64) - self.obs_mean) / self.obs_std
        else:
            x = np.asarray(self.encode(np.asarray(obs, np.float32)), np.float64)
        return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-8)

    def frame_rewards(self, frames: np.ndarray) -> np.ndarray:
        """(T+1,) unscaled rewards of an episode's frames against the closest demo."""
        import ot  # POT, only where rewards are computed

        x, best = self._unit(frames), None
        for y in self.demos:
            cost = 1 - x @ y.T
            plan = ot.sinkhorn(np.full(len(x), 1 / len(x)), np.full(len(y), 1 / len(y)), cost, self.epsilon,
                               numItermax=self.iters, warn=False)
            rewards = -(plan * cost).sum(1)
            if best is None or rewards.sum() > best.sum():
                best = rewards
        return best

    def relabel(self, rows: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """One episode's rows with their ``reward`` replaced by the transport reward."""
        rewards = self.frame_rewards(torch.cat([rows["obs"], rows["next_obs"][-1:]]).numpy())
        if self.scale is None:
            self.scale = 10.0 / max(abs(float(rewards.sum())), 1e-8)
        return {**rows, "reward": torch.from_numpy(self.scale * rewards[1:]).float()}

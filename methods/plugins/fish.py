"""``fish``: FISH (Haldar et al. 2023), a nearest-neighbour base from the demos corrected by a
small learned offset, trained on optimal-transport rewards.

As the Policy Decorator paper runs it (methods_spec section 4), on states: the base is VINN with
k = 1 (the action of the demo frame nearest in z-scored observation space, skipping a frame
already chosen more than ``tolerance`` times among the env's last ``memory`` choices, FISH's
anti-repeat buffer); the executed action is clip(a_vinn + ``offset_scale`` * offset, -1, 1) with
the offset actor seeing [s, a_vinn] and the critic Q(s, [a_vinn, offset]), a_vinn stored at s and
s' when collected (the fix for the official code's off-by-one, methods_spec section 4);
DrQ-v2 updates (``run_defaults``: fixed-std 0.1 exploration, noise clipped at 0.3, 3-step
returns, no entropy); rewards by optimal transport to the demos when each episode ends
(``methods.ot_reward``), not the env's success. Step 0 evaluates the VINN base alone. FISH's BYOL
image encoder and the tiling of actions in the networks' inputs are not used: states.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import torch

from methods.method import EVAL_BASE, ActOut, Method, register_method
from methods.offline import method_demos
from methods.ot_reward import OTOptions, OTRewarder


class NearestNeighbourBase:
    """VINN with k = 1 and FISH's anti-repeat rule, for N envs (each with its own recent choices)."""

    def __init__(self, obs: np.ndarray, actions: np.ndarray, num_envs: int, memory: int, tolerance: int):
        mean, std = obs.mean(0), np.maximum(obs.std(0), 1e-6)
        self.mean, self.std = torch.from_numpy(mean).float(), torch.from_numpy(std).float()
        self.frames = (torch.from_numpy(obs).float() - self.mean) / self.std
        self.actions = torch.from_numpy(np.clip(actions, -1, 1)).float()
        self.memory, self.tolerance = memory, tolerance
        self.recent: list[list[int]] = [[] for _ in range(num_envs)]

    def for_envs(self, num_envs: int) -> NearestNeighbourBase:
        """The same demo index (shared, not copied) acting in ``num_envs`` other envs."""
        twin = copy.copy(self)
        twin.recent = [[] for _ in range(num_envs)]
        return twin

    def act(self, obs: torch.Tensor, envs: list[int] | None = None, update: bool = True) -> torch.Tensor:
        """(len(envs), A) actions for ``obs`` of those envs (all by default); ``update`` False peeks."""
        envs = list(range(len(self.recent))) if envs is None else envs
        dist = torch.cdist((obs - self.mean) / self.std, self.frames)
        order = dist.topk(min(self.memory + 1, len(self.frames)), largest=False).indices.tolist()  # enough to skip past
        picks = []
        for row, env in enumerate(envs):
            recent = self.recent[env]
            pick = next((i for i in order[row] if recent.count(i) <= self.tolerance), order[row][0])
            if update:
                recent.append(pick)
                del recent[:-self.memory]
            picks.append(pick)
        return self.actions[picks]

    def reset(self, mask: torch.Tensor) -> None:
        for env in torch.nonzero(mask).flatten().tolist():
            self.recent[env] = []


@dataclass
class FISHOptions(OTOptions):
    """Args:
    offset_scale: the offset's bound around the base action (FISH: 0.2).
    memory: recent choices the anti-repeat rule looks at (FISH: 3).
    tolerance: times a demo frame may appear among them and still be chosen (FISH: 1).
    num_demos: demonstrations used (FISH: 1-2; None: all of a file, or as many generated demos as
        base training uses).
    """

    offset_scale: float = 0.2
    memory: int = 3
    tolerance: int = 1

    def __post_init__(self):
        super().__post_init__()
        if self.offset_scale <= 0 or self.memory < 1 or self.tolerance < 0:
            raise ValueError("offset_scale must be > 0, memory >= 1 and tolerance >= 0")


@register_method
class FISH(Method):
    name = "fish"
    description = "FISH: a nearest-neighbour base from the demos plus a learned offset, on transport rewards"
    Config = FISHOptions
    run_defaults = ("sac.fixed_std=0.1", "sac.n_step=3", "sac.entropy_backup=False")
    relabels_episodes = True

    def __init__(self, cfg: FISHOptions, ctx):
        super().__init__(cfg, ctx)
        dataset = method_demos(self)
        obs = np.concatenate([e.observations for e in dataset.episodes]).astype(np.float32)
        actions = np.concatenate([e.actions for e in dataset.episodes]).astype(np.float32)
        self.vinn = NearestNeighbourBase(obs, actions, ctx.num_envs, cfg.memory, cfg.tolerance)
        self.eval_vinn = self.vinn.for_envs(ctx.eval_envs)
        self.rewarder = OTRewarder(dataset, cfg.sinkhorn_epsilon, cfg.sinkhorn_iters, cfg.reward_scale)
        self.num_demos, self.demo_steps = dataset.num_episodes, len(obs)
        self._next_base: torch.Tensor | None = None  # VINN's action at the current training obs

    @property
    def base_at_step0(self) -> bool:
        return True

    @property
    def actor_in_dim(self) -> int:
        return self.obs_dim + self.act_dim

    @property
    def critic_action_dim(self) -> int:
        return 2 * self.act_dim

    def extra_fields(self) -> dict[str, int]:
        return {"base": self.act_dim, "base_next": self.act_dim}

    # ---- acting ---------------------------------------------------------------------------------
    def _base(self, obs: torch.Tensor) -> torch.Tensor:
        if self._next_base is None:
            self._next_base = self.vinn.act(obs)
        return self._next_base

    def _compose(self, base: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
        return (base + self.cfg.offset_scale * offset).clamp(-1, 1)

    def act(self, obs, mode, step):
        base = self._base(obs)
        out = self.policy_output(obs, mode, actor_in=torch.cat([obs, base], -1))
        return ActOut(self._compose(base, out).view(len(obs), 1, self.act_dim), out, {"base": base})

    def after_decision(self, next_obs, final_obs, done):
        base_next = torch.empty(len(next_obs), self.act_dim)
        if done.any():
            envs = torch.nonzero(done).flatten().tolist()
            base_next[done] = self.vinn.act(final_obs[done], envs, update=False)
        self.vinn.reset(done)
        self._next_base = None
        base_next[~done] = self._base(next_obs)[~done]
        return {"base_next": base_next}

    def eval_act(self, obs, mode):
        base = self.eval_vinn.act(obs)
        if mode == EVAL_BASE:
            return base
        return self._compose(base, self.policy_output(obs, mode, actor_in=torch.cat([obs, base], -1)))

    def reset_eval(self, mask):
        self.eval_vinn.reset(mask)

    # ---- SAC maps -------------------------------------------------------------------------------
    def actor_input(self, obs, batch, next_state):
        return torch.cat([obs, batch["base_next" if next_state else "base"]], -1)

    def critic_action(self, actor_out, batch, next_state):
        return torch.cat([batch["base_next" if next_state else "base"], actor_out], -1)

    def relabel_episode(self, rows):
        return self.rewarder.relabel(rows)

    # ---- bookkeeping ----------------------------------------------------------------------------
    def train_metrics(self) -> dict[str, float]:
        return {"ot_reward_scale": float(self.rewarder.scale or 0.0)}

    def resolved(self) -> dict:
        return {"offset_scale": self.cfg.offset_scale, "demos": self.num_demos, "demo_steps": self.demo_steps}

    def state_dict(self) -> dict:
        return {"recent": [list(r) for r in self.vinn.recent], "next_base": self._next_base,
                "scale": self.rewarder.scale}

    def load_state_dict(self, state: dict) -> None:
        self.vinn.recent = [list(r) for r in state["recent"]]
        self._next_base, self.rewarder.scale = state["next_base"], state["scale"]

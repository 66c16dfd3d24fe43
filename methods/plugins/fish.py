"""``fish``: FISH (Haldar et al. 2023), a nearest-neighbour base from the demos corrected by a
small learned offset, trained on optimal-transport rewards.

As the Policy Decorator paper runs it (``appendix:baselines``; methods_spec section 4), on
states: the representation is the frozen base's own (``space=base``: the features under its
regression head, the GPT's output for a BeT, as the paper's "GPT backbone as the representation
network"); VINN with k = 1 picks the demo frame nearest in that space under FISH's anti-repeat
buffer (``AntiRepeat``, the original ``HigherThresholdNearestNeighborBuffer``), and the
transport reward compares episodes with the demos in the same space. The executed action is
clip(a_vinn + ``offset_scale`` * offset, -1, 1) with the offset actor seeing [s, a_vinn] and the
critic Q(s, [a_vinn, offset]), a_vinn stored at s and s' when collected (the fix for the
official code's off-by-one, methods_spec section 4); DrQ-v2 updates (``run_defaults``: fixed-std
0.1 exploration, noise clipped at 0.3, 3-step returns, no entropy); rewards by optimal
transport when each episode ends, not the env's success. Step 0 evaluates the VINN base alone.
``space=obs`` uses z-scored observations instead (no representation network). Departures: the
actor and critic read the state, not the representation, and actions are not tiled.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import torch

from methods.finetune import demo_windows
from methods.method import EVAL_BASE, ActOut, BasePolicyMethod, register_method
from methods.offline import method_demos
from methods.ot_reward import OTOptions, OTRewarder

SPACES = ("base", "obs")


class AntiRepeat:
    """FISH's anti-repeat rule for one env: a count per demo frame and a FIFO of exempted ones.

    Walking the candidates nearest first, it skips exempted frames; a frame seen before has its
    count raised, and past ``tolerance`` the count resets and the frame is exempted (the FIFO
    holds ``size``); otherwise, or for a frame never seen (count 1), that frame is the pick. If
    every candidate is skipped, the last one is."""

    def __init__(self, size: int, tolerance: int):
        self.size, self.tolerance = size, tolerance
        self.counts: dict[int, int] = {}
        self.exempted: list[int] = []

    def pick(self, candidates: list[int]) -> int:
        for frame in candidates:
            if frame in self.exempted:
                continue
            if frame not in self.counts:
                self.counts[frame] = 1
                return frame
            self.counts[frame] += 1
            if self.counts[frame] <= self.tolerance:
                return frame
            self.counts[frame] = 0
            self.exempted = (self.exempted + [frame])[-self.size:]
        return candidates[-1]

    def state(self) -> dict:
        return {"counts": dict(self.counts), "exempted": list(self.exempted)}

    def load(self, state: dict) -> None:
        self.counts, self.exempted = {int(k): v for k, v in state["counts"].items()}, list(state["exempted"])


class NearestNeighbourBase:
    """VINN with k = 1 and FISH's anti-repeat rule over ``size + 1`` candidates, for N envs."""

    def __init__(self, features: torch.Tensor, actions: np.ndarray, num_envs: int, size: int, tolerance: int):
        self.frames = features
        self.actions = torch.from_numpy(np.clip(actions, -1, 1)).float()
        self.size, self.tolerance = size, tolerance
        self.rules = [AntiRepeat(size, tolerance) for _ in range(num_envs)]

    def for_envs(self, num_envs: int) -> NearestNeighbourBase:
        """The same demo index (shared, not copied) acting in ``num_envs`` other envs."""
        twin = copy.copy(self)
        twin.rules = [AntiRepeat(self.size, self.tolerance) for _ in range(num_envs)]
        return twin

    def act(self, features: torch.Tensor, envs: list[int] | None = None, update: bool = True) -> torch.Tensor:
        """(len(envs), A) actions at ``features`` of those envs (all by default); ``update`` False peeks."""
        envs = list(range(len(self.rules))) if envs is None else envs
        dist = torch.cdist(features, self.frames)
        order = dist.topk(min(self.size + 1, len(self.frames)), largest=False).indices.tolist()
        picks = []
        for row, env in enumerate(envs):
            rule = self.rules[env] if update else copy.deepcopy(self.rules[env])
            picks.append(rule.pick(order[row]))
        return self.actions[picks]

    def reset(self, mask: torch.Tensor) -> None:
        for env in torch.nonzero(mask).flatten().tolist():
            self.rules[env] = AntiRepeat(self.size, self.tolerance)


@dataclass
class FISHOptions(OTOptions):
    """Args:
    space: where neighbours and transport costs are computed: ``base`` (the frozen base's
        representation, the paper's) or ``obs`` (z-scored observations).
    offset_scale: the offset's bound around the base action (FISH: 0.2).
    memory: size of the anti-repeat rule's exempted FIFO (FISH: 3; it looks at memory + 1 neighbours).
    tolerance: picks of a frame before it is exempted (FISH: 1).
    num_demos: demonstrations used (FISH: 1-2; None: all of a file, or as many generated demos as
        base training uses).
    """

    space: str = "base"
    offset_scale: float = 0.2
    memory: int = 3
    tolerance: int = 1

    def __post_init__(self):
        super().__post_init__()
        if self.space not in SPACES:
            raise ValueError(f"space must be one of {', '.join(SPACES)}, got {self.space!r}")
        if self.offset_scale <= 0 or self.memory < 1 or self.tolerance < 0:
            raise ValueError("offset_scale must be > 0, memory >= 1 and tolerance >= 0")


@register_method
class FISH(BasePolicyMethod):
    name = "fish"
    description = "FISH: a nearest-neighbour base in the base's representation plus a learned offset, on transport rewards"
    Config = FISHOptions
    run_defaults = ("sac.fixed_std=0.1", "sac.n_step=3", "sac.entropy_backup=False")
    relabels_episodes = True

    @classmethod
    def refuses_base(cls, arch: str) -> str | None:
        from methods.base.models import BaseModel, get_arch

        if get_arch(arch)[0].features is BaseModel.features:
            return f"fish acts one step at a time in a base's representation (mlp, rnn, cnn, bet); {arch} acts in chunks"
        return None

    def __init__(self, cfg: FISHOptions, ctx):
        super().__init__(cfg, ctx)
        dataset = method_demos(self)
        self.stats = dataset.stats
        self.history = self.base.history_len if cfg.space == "base" else 1
        frames = [np.asarray(e.observations, np.float32) for e in dataset.episodes]
        actions = np.concatenate([e.actions for e in dataset.episodes]).astype(np.float32)
        features = torch.cat([self._features(f) for f in frames])
        self.vinn = NearestNeighbourBase(features, actions, ctx.num_envs, cfg.memory, cfg.tolerance)
        self.eval_vinn = self.vinn.for_envs(ctx.eval_envs)
        self.rewarder = OTRewarder(dataset, cfg.sinkhorn_epsilon, cfg.sinkhorn_iters, cfg.reward_scale,
                                   encode=lambda f: self._features(f).numpy())
        self.num_demos, self.demo_steps = dataset.num_episodes, len(actions)
        self._next_base: torch.Tensor | None = None  # VINN's action at the current training obs

    # ---- the representation -----------------------------------------------------------------
    @torch.no_grad()
    def _features(self, frames: np.ndarray | torch.Tensor) -> torch.Tensor:
        """(T, F): the features of one episode's consecutive frames (windows padded at its start)."""
        frames = torch.as_tensor(frames, dtype=torch.float32)
        if self.cfg.space == "obs":
            mean, std = torch.from_numpy(self.stats.obs_mean), torch.from_numpy(np.maximum(self.stats.obs_std, 1e-6))
            return (frames - mean) / std
        return self._window_features(demo_windows(self.base.norm.obs(frames), self.history))

    @torch.no_grad()
    def _window_features(self, windows: torch.Tensor) -> torch.Tensor:
        if self.cfg.space == "obs":
            return self._features(windows[:, -1])
        model = self.base.model
        if model.training:  # the representation is deterministic, whatever the base's rollout mode
            model.eval()
        return model.features(windows)

    def _current_features(self, policy, obs: torch.Tensor) -> torch.Tensor:
        if self.cfg.space == "obs":
            return self._features(obs)
        policy.push(obs)
        return self._window_features(policy.window())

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
            self._next_base = self.vinn.act(self._current_features(self.base, obs))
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
            if self.cfg.space == "obs":
                final = self._features(final_obs[done])
            else:
                final = self._window_features(self.base.peek_window(final_obs)[done])
            base_next[done] = self.vinn.act(final, envs, update=False)
        self.vinn.reset(done)
        self.base.reset(done)
        self._next_base = None
        base_next[~done] = self._base(next_obs)[~done]
        return {"base_next": base_next}

    def eval_act(self, obs, mode):
        base = self.eval_vinn.act(self._current_features(self.eval_base, obs))
        if mode == EVAL_BASE:
            return base
        return self._compose(base, self.policy_output(obs, mode, actor_in=torch.cat([obs, base], -1)))

    def reset_eval(self, mask):
        super().reset_eval(mask)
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
        return {"space": self.cfg.space, "features": int(self.vinn.frames.shape[1]),
                "offset_scale": self.cfg.offset_scale, "demos": self.num_demos, "demo_steps": self.demo_steps}

    def state_dict(self) -> dict:
        return {**super().state_dict(), "rules": [r.state() for r in self.vinn.rules], "next_base": self._next_base,
                "scale": self.rewarder.scale}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        for rule, saved in zip(self.vinn.rules, state["rules"]):
            rule.load(saved)
        self._next_base, self.rewarder.scale = state["next_base"], state["scale"]

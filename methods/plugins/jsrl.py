"""``jsrl``: Jump-Start RL (Uchendu et al. 2023) with the base as guide (methods_spec section 3).

In each training episode the base acts for the first h decisions, then a fresh full-action SAC
policy; all transitions go into one buffer. h starts at the mean length of the base's
successful episodes among ``h0_episodes`` (the paper's ``appendix:baselines``: 100) and moves
``step`` decisions back whenever the moving-average success of the combined policy (evaluated at
h after each reported evaluation, ``window`` of them) is within ``tolerance`` of the best so far
(the JS port's ``JSRLAfterEvalCallback`` rule). Reported evaluations use the learned policy alone
(h = 0, ``success_once``); each row also has the combined policy's success
(``jsrl_combined_success``), the h it ran at (``jsrl_combined_h``), the moving average
(``jsrl_moving_success``) and the h training goes on with (``jsrl_h``).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import torch

from methods.method import CURRICULUM, EVAL, EVAL_BASE, ActOut, BasePolicyMethod, register_method


@dataclass
class JSRLConfig:
    """Args:
    step: decisions h moves back per curriculum stage (paper: 10).
    window: evaluations in the moving average of the combined policy's success (the JSRL paper
        averages; the JS port's default of 1 does not). 3: one 50-episode success rate has a
        standard error of up to 0.07, twice the tolerance (5% of a best of 0.6 is 0.03), so with
        1 the noise alone decides each move; 3 cuts it by sqrt(3) and still lets h move from the
        4th evaluation on (a quick run has 10).
    tolerance: relative tolerance to the best moving average for moving on.
    curriculum_episodes: episodes of each combined-policy evaluation (None: as the reported one).
    h0_episodes: base episodes h0 is measured on (paper: 100): the step-0 evaluation's, plus a
        base evaluation of this many episodes (same fixed seeds) where it has fewer.
    """

    step: int = 10
    window: int = 3
    tolerance: float = 0.05
    curriculum_episodes: int | None = None
    h0_episodes: int = 100

    def __post_init__(self):
        if self.step < 1 or self.window < 1 or self.h0_episodes < 1 or not 0 <= self.tolerance < 1:
            raise ValueError("step, window and h0_episodes must be >= 1 and tolerance in [0, 1)")


@register_method
class JSRL(BasePolicyMethod):
    name = "jsrl"
    image_obs = True
    evaluation_steers_training = True  # the curriculum moves on the evaluations' success
    Config = JSRLConfig
    description = "Jump-Start RL: the base guides the first h steps, a new SAC policy the rest"
    eval_metrics = ("jsrl_h", "jsrl_combined_h", "jsrl_combined_success")

    def __init__(self, cfg: JSRLConfig, ctx):
        super().__init__(cfg, ctx)
        self.h: int | None = None  # set from the step-0 base evaluation
        self.t = torch.zeros(ctx.num_envs, dtype=torch.long)  # decisions into each training episode
        self.eval_t = torch.zeros(ctx.eval_envs, dtype=torch.long)
        self.eval_h = 0
        self.successes: deque[float] = deque(maxlen=cfg.window)
        self.best: float | None = None
        self.tolerated = 0.0

    @property
    def horizon(self) -> int:
        return self.h if self.h is not None else self.spec.horizon

    def act(self, obs, mode, step):
        n = len(obs)
        guided = self.t < self.horizon
        action = self.policy_output(obs, mode)
        if guided.any():
            self.base.act(obs, guided)  # only guided envs feed the guide (its history starts with the episode)
            action[guided] = self.base.current_chunk()[guided].flatten(1)
        self.t += 1
        return ActOut(action.view(n, self.chunk, self.act_dim), action)

    def observe(self, obs, active):
        self.base.act(obs, active & (self.t <= self.horizon))

    def after_decision(self, next_obs, final_obs, done):
        self.base.reset(done)
        self.t[done] = 0
        return {}

    def reset_eval(self, mask):
        super().reset_eval(mask)
        self.eval_t[mask] = 0

    def eval_act(self, obs, mode):
        if mode == EVAL_BASE:
            return self.eval_step(obs, EVAL_BASE)[0]
        h = self.horizon * self.chunk if mode == CURRICULUM else 0  # in env steps
        guided = self.eval_t < h
        action = self.policy_output(obs, EVAL) if self.chunk == 1 else self._learned_chunk_step(obs)
        if guided.any():
            base = self.eval_base.act(obs, guided)
            action[guided] = base[guided]
        self.eval_t += 1
        return action

    def _learned_chunk_step(self, obs):
        """The learned policy's action this env step, from its chunk queried at chunk starts."""
        pos = self.eval_t % self.chunk
        start = pos == 0
        if start.any():
            self._eval_out[start] = self.policy_output(obs[start], EVAL).view(-1, self.chunk, self.act_dim)
        return self._eval_out[torch.arange(len(obs)), pos].clone()

    def on_eval(self, result, step, evaluate):
        if step == 0:  # the base alone: h0 = mean length of its successful episodes, in decisions
            n = self.cfg.h0_episodes
            episodes = result.episodes if len(result.episodes) >= n else evaluate(EVAL_BASE, n).episodes
            lengths = [e.length for e in episodes[:n] if e.success_once]
            mean_len = sum(lengths) / len(lengths) if lengths else self.spec.horizon
            self.h = max(0, round(mean_len / self.chunk))
            return {"jsrl_h": self.h}
        h = self.h
        curriculum = evaluate(CURRICULUM, self.cfg.curriculum_episodes)
        self.successes.append(curriculum.success_once)
        moved, m = False, None
        if len(self.successes) == self.successes.maxlen:
            m = sum(self.successes) / len(self.successes)
            if self.best is None:
                self.best = m
            elif m >= self.tolerated and self.h > 0:
                self.h, moved = max(0, self.h - self.cfg.step), True
            if m >= self.best:
                self.best, self.tolerated = m, m - self.cfg.tolerance * abs(m)
        return {"jsrl_h": self.h, "jsrl_combined_h": h, "jsrl_combined_success": curriculum.success_once,
                "jsrl_moving_success": m, "jsrl_moved": moved}

    def train_metrics(self):
        return {"jsrl_h": float(self.horizon)}

    def state_dict(self):
        return {**super().state_dict(), "h": self.h, "t": self.t.clone(), "successes": list(self.successes),
                "best": self.best, "tolerated": self.tolerated}

    def load_state_dict(self, state):
        super().load_state_dict(state)
        self.h, self.t = state["h"], state["t"].clone()
        self.successes = deque(state["successes"], maxlen=self.cfg.window)
        self.best, self.tolerated = state["best"], state["tolerated"]

"""JSRL's curriculum on hand-made evaluation results: the moving-average rule on a synthetic
success sequence, h0 from 100 base episodes, and what each evaluation row records (the real
run's eval.csv: ``tests/methods/test_online.py``)."""

from __future__ import annotations

import pytest
import torch

from methods.evaluation import EvalResult
from methods.method import CURRICULUM, EVAL_BASE, MethodContext, all_eval_metrics
from methods.plugins.jsrl import JSRL, JSRLConfig
from tasks.envs import EpisodeResult
from tasks.registry import get_task


def jsrl(**options) -> JSRL:
    """A JSRL method without envs or networks (its base is never asked to act here)."""
    ctx = MethodContext(spec=get_task("adroit/Door"), num_envs=2, eval_envs=2, make_base=lambda n, seed: None,
                        base_arch="mlp", chunk=1, seed=0, generator=torch.Generator())
    return JSRL(JSRLConfig(**options), ctx)


def result(successes: list[bool], lengths: list[int]) -> EvalResult:
    return EvalResult([EpisodeResult(i, i, s, s, float(s), n, not s) for i, (s, n) in enumerate(zip(successes, lengths))])


def rate(p: float, episodes: int = 10) -> EvalResult:
    wins = round(p * episodes)
    return result([True] * wins + [False] * (episodes - wins), [50] * episodes)


class Evaluations:
    """``evaluate(mode, episodes)`` for ``on_eval``: each CURRICULUM call returns the next success
    rate and records the h it ran at; EVAL_BASE calls return ``base``."""

    def __init__(self, method, rates=(), base=None):
        self.method, self.rates, self.base, self.calls = method, list(rates), base, []

    def __call__(self, mode, episodes=None):
        self.calls.append((mode, episodes, self.method.horizon))
        return self.base if mode == EVAL_BASE else rate(self.rates.pop(0))


def test_h_moves_back_on_the_moving_average_of_three_evaluations():
    """The rule (JS port, JSRL paper): once the window is full, best = the first average; then h
    moves back by ``step`` whenever the average is at least the tolerated 95% of the best. Hand
    trace for 0.6, 0.2, 0.7, 0.6, 0.6, 0.9, 0.3 at window 3: averages -, -, 0.5 (best), 0.5,
    0.633, 0.7, 0.6 (< 0.665) -> h 40, 40, 40, 30, 20, 10, 10. Window 1 (the old rule) moves on
    single evaluations: 40, 40, 30, 30, 30, 20, 20."""
    method = jsrl(step=10)
    assert method.cfg.window == 3
    method.h = 40
    rates = [0.6, 0.2, 0.7, 0.6, 0.6, 0.9, 0.3]
    evaluate = Evaluations(method, rates)
    rows = [method.on_eval(rate(0.0), step, evaluate) for step in range(1, 8)]
    assert [r["jsrl_h"] for r in rows] == [40, 40, 40, 30, 20, 10, 10]
    assert [r["jsrl_moved"] for r in rows] == [False, False, False, True, True, True, False]
    averages = [r["jsrl_moving_success"] for r in rows]
    assert averages[:2] == [None, None]
    assert averages[2:] == pytest.approx([0.5, 0.5, 1.9 / 3, 0.7, 0.6])
    # each combined evaluation ran at the h in force before it, and its row says so
    assert [r["jsrl_combined_h"] for r in rows] == [h for _, _, h in evaluate.calls] == [40, 40, 40, 40, 30, 20, 10]
    assert [r["jsrl_combined_success"] for r in rows] == pytest.approx(rates)
    assert all(mode == CURRICULUM for mode, _, _ in evaluate.calls)

    single = jsrl(step=10, window=1)
    single.h = 40
    trace = [single.on_eval(rate(0.0), s, Evaluations(single, [p]))["jsrl_h"] for s, p in enumerate(rates, 1)]
    assert trace == [40, 40, 30, 30, 30, 20, 20]


def test_h0_is_the_mean_successful_length_of_100_base_episodes():
    """The step-0 evaluation has 50 episodes: 100 are run (the same fixed seeds first) and h0 is
    the mean length of their successful ones, 100, not the first 50's 80."""
    method = jsrl()
    half = ([True, False] * 25, [80, 300] * 25)  # 25 successes of 80 steps
    first = result(*half)
    hundred = result(half[0] * 2, half[1] + [120, 300] * 25)  # the same 50, then 25 successes of 120
    evaluate = Evaluations(method, base=hundred)
    row = method.on_eval(first, 0, evaluate)
    assert evaluate.calls == [(EVAL_BASE, 100, 300)]  # before h0, h is the horizon
    assert method.h == row["jsrl_h"] == 100

    enough = jsrl(h0_episodes=50)  # the step-0 evaluation already has them: no extra episodes
    calls = Evaluations(enough)
    enough.on_eval(first, 0, calls)
    assert calls.calls == [] and enough.h == 80


def test_the_combined_policy_columns_are_kept_by_results():
    assert {"jsrl_h", "jsrl_combined_h", "jsrl_combined_success"} <= set(all_eval_metrics())

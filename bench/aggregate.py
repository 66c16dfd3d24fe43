"""Aggregates across tasks with stratified-bootstrap CIs (rliable's estimators), seeded and cached.

Scores are success rates (already in [0, 1]) as (runs, tasks[, steps]) arrays per algorithm;
shapes are checked (swapped axes silently give zero-width CIs, rliable#20). The metrics are
rliable's (IQM, mean, median of task means, optimality gap, score distribution, probability of
improvement = Mann-Whitney U / (n m)) with its stratified bootstrap (runs resampled within each
task, a run's whole curve together) and percentile CIs, but computed for all replicates at once
in NumPy: rliable calls the metric once per replicate (per task and replicate for the
probability of improvement), which took 16-260 s per figure for 9 methods x 8 tasks x 10 seeds.
tests/bench/test_sweep.py checks the point estimates equal rliable's and the CIs agree to
bootstrap noise. Each algorithm's draws come from its own generator, seeded by its name (not
the global NumPy state, nor a stream shared with the other algorithms), and each algorithm's
result is cached on disk keyed by a hash of its inputs.
"""

from __future__ import annotations

import functools
import hashlib
import json
import pickle
from pathlib import Path

import numpy as np
import pandas as pd
import scipy.stats

from tasks.errors import BenchError

SEED = 0


def score_arrays(curves: pd.DataFrame, final_only: bool = True) -> tuple[dict[str, np.ndarray], list[str], list]:
    """{algorithm: (runs, tasks) or (runs, tasks, steps)} from aligned curves; algorithms are
    ``method`` or ``method/variant`` when a method has several variants. Runs are truncated to
    the smallest seed count of a task (rliable needs rectangles)."""
    algos = {}
    variants = curves.index.to_frame(index=False).groupby("method")["variant"].nunique()
    tasks = sorted(curves.index.get_level_values("task").unique())
    steps = [c for c in curves.columns if curves[c].notna().all()]
    for (method, variant), cell in curves.groupby(level=["method", "variant"]):
        name = method if variants[method] == 1 else f"{method}/{variant}"
        per_task = []
        for task in tasks:
            rows = cell.xs(task, level="task") if task in cell.index.get_level_values("task") else None
            if rows is None:
                break
            per_task.append(rows[steps].to_numpy(dtype=float))
        if len(per_task) != len(tasks):
            continue  # an algorithm must cover every task to be aggregated
        runs = min(len(p) for p in per_task)
        stacked = np.stack([p[:runs] for p in per_task], axis=1)  # (runs, tasks, steps)
        algos[name] = stacked[:, :, -1] if final_only else stacked
    if not algos:
        raise BenchError("no method covers every task: nothing to aggregate")
    return algos, tasks, steps


def _iqm(x: np.ndarray) -> np.ndarray:
    """IQM over runs x tasks of (reps, runs, tasks[, steps]) -> (reps[, steps])."""
    return scipy.stats.trim_mean(x.reshape(x.shape[0], x.shape[1] * x.shape[2], *x.shape[3:]), 0.25, axis=1)


def _aggregates(x: np.ndarray) -> np.ndarray:
    """(reps, runs, tasks) -> (reps, 4): IQM, mean, median of task means, optimality gap."""
    return np.stack([_iqm(x), x.mean(axis=(1, 2)), np.median(x.mean(axis=1), axis=1),
                     1.0 - np.minimum(x, 1.0).mean(axis=(1, 2))], axis=1)


def _resample_runs(x: np.ndarray, reps: int, rng: np.random.Generator) -> np.ndarray:
    """(reps, runs, tasks[, steps]): runs drawn with replacement within each task."""
    index = rng.integers(0, x.shape[0], size=(reps, *x.shape[:2]))
    index = index.reshape(index.shape + (1,) * (x.ndim - 2))
    return np.take_along_axis(np.broadcast_to(x, (reps, *x.shape)), index, axis=1)


def _bootstrap(stat, arrays: tuple[np.ndarray, ...], reps: int, rng: np.random.Generator) -> tuple:
    """(point estimate, 95% percentile CI (2, ...)) of ``stat`` over independent stratified
    resamples of each array; replicates computed in blocks of bounded memory."""
    size = sum(a.size for a in arrays) * (arrays[0].shape[0] if len(arrays) > 1 else 1)
    block = max(1, 4_000_000 // size)
    samples = np.concatenate([stat(*(_resample_runs(a, n, rng) for a in arrays))
                              for n in [block] * (reps // block) + [reps % block] if n])
    point = stat(*(a[None] for a in arrays))[0]
    return point, np.percentile(samples, [2.5, 97.5], axis=0)


def _cached(cache_dir: Path | None, key: dict, compute):
    if cache_dir is None:
        return compute()
    digest = hashlib.sha1(pickle.dumps(key)).hexdigest()[:16]
    path = cache_dir / f"rliable_{digest}.pkl"
    if path.exists():
        return pickle.loads(path.read_bytes())
    value = compute()
    cache_dir.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_bytes(pickle.dumps(value))
    tmp.replace(path)
    return value


def _check_final(scores: dict[str, np.ndarray]) -> None:
    for name, s in scores.items():
        if s.ndim != 2:
            raise BenchError(f"{name}: final scores must be (runs, tasks), got {s.shape}")


def _generator(name: str) -> np.random.Generator:
    """The bootstrap draws of one algorithm, seeded by SEED and its name: its CI depends on its
    own scores alone, not on which others share the table or how many seeds they have."""
    return np.random.default_rng([SEED, int.from_bytes(hashlib.sha256(name.encode()).digest()[:8], "little")])


def _per_algorithm(kind: str, scores: dict, stat, reps: int, cache_dir: Path | None) -> dict:
    results = {}
    for name, arrays in scores.items():
        arrays = arrays if isinstance(arrays, tuple) else (arrays,)
        key = {"kind": kind, "reps": reps, "seed": SEED, "name": name, "scores": arrays}
        results[name] = _cached(cache_dir, key, functools.partial(_bootstrap, stat, arrays, reps, _generator(name)))
    return {"point": {n: r[0] for n, r in results.items()}, "ci": {n: r[1] for n, r in results.items()}}


def interval_estimates(scores: dict[str, np.ndarray], reps: int = 10_000, cache_dir: Path | None = None) -> dict:
    """IQM, mean, median, optimality gap of final scores: point (4,) and CI (2, 4) each."""
    _check_final(scores)
    return _per_algorithm("intervals", scores, _aggregates, reps, cache_dir)


def iqm_curve(curves: dict[str, np.ndarray], reps: int = 2_000, cache_dir: Path | None = None) -> dict:
    """IQM at every evaluation step of (runs, tasks, steps) scores, with CIs (2, steps)."""
    return _per_algorithm("iqm_curve", curves, _iqm, reps, cache_dir)


PROFILE_TAUS = np.linspace(0.0, 1.0, 41)


def performance_profile(scores: dict[str, np.ndarray], reps: int = 2_000, cache_dir: Path | None = None) -> dict:
    """Score distribution (fraction of runs x tasks above tau) at each tau, with CIs."""
    _check_final(scores)
    result = _per_algorithm("profile", scores, lambda x: (x[..., None] > PROFILE_TAUS).mean(axis=(1, 2)),
                            reps, cache_dir)
    return {"taus": PROFILE_TAUS, "profiles": result["point"], "ci": result["ci"]}


def _improvement(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """P(X > Y) + P(X = Y) / 2 per task, averaged over tasks, for (reps, runs, tasks) stacks:
    rliable's Mann-Whitney U / (n m), ties included."""
    greater = (x[:, :, None, :] > y[:, None, :, :]).mean(axis=(1, 2))
    equal = (x[:, :, None, :] == y[:, None, :, :]).mean(axis=(1, 2))
    return (greater + 0.5 * equal).mean(axis=-1)[:, None]


def probability_of_improvement(scores: dict[str, np.ndarray], reference: str, reps: int = 2_000,
                               cache_dir: Path | None = None) -> dict:
    """P(reference > other) for every other algorithm: point (float) and CI (2, 1)."""
    _check_final(scores)
    others = [a for a in scores if a != reference]
    if reference not in scores or not others:
        return {}
    pairs = {f"{reference},{o}": (scores[reference], scores[o]) for o in others}
    result = _per_algorithm("poi", pairs, _improvement, reps, cache_dir)
    return {"point": {k: float(v[0]) for k, v in result["point"].items()}, "ci": result["ci"]}


def to_jsonable(result: dict) -> dict:
    return json.loads(json.dumps(result, default=lambda x: np.asarray(x).tolist()))

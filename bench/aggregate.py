"""rliable aggregates across tasks with stratified-bootstrap CIs, seeded and cached.

Scores are success rates (already in [0, 1]). rliable expects (runs, tasks[, steps]) arrays per
algorithm; shapes are checked (swapped axes silently give zero-width CIs, rliable#20), its
bootstrap draws from the global NumPy RNG (seeded here before every call), and results are
cached on disk keyed by a hash of the inputs.
"""

from __future__ import annotations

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
    return scipy.stats.trim_mean(x.reshape(x.shape[0] * x.shape[1], -1), 0.25, axis=0)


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


def interval_estimates(scores: dict[str, np.ndarray], reps: int = 10_000, cache_dir: Path | None = None) -> dict:
    """IQM, mean, median, optimality gap of final scores with 95% CIs."""
    from rliable import library as rly
    from rliable import metrics

    for name, s in scores.items():
        if s.ndim != 2:
            raise BenchError(f"{name}: final scores must be (runs, tasks), got {s.shape}")

    def compute():
        func = lambda x: np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x),  # noqa: E731
                                   metrics.aggregate_median(x), metrics.aggregate_optimality_gap(x)])
        np.random.seed(SEED)
        point, ci = rly.get_interval_estimates(scores, func, reps=reps)
        return {"point": point, "ci": ci}

    return _cached(cache_dir, {"kind": "intervals", "reps": reps, "scores": scores}, compute)


def iqm_curve(curves: dict[str, np.ndarray], reps: int = 2_000, cache_dir: Path | None = None) -> dict:
    """IQM at every evaluation step with CIs (vectorised trim_mean, not a per-step loop)."""
    from rliable import library as rly

    def compute():
        np.random.seed(SEED)
        point, ci = rly.get_interval_estimates(curves, _iqm, reps=reps)
        return {"point": point, "ci": ci}

    return _cached(cache_dir, {"kind": "iqm_curve", "reps": reps, "scores": curves}, compute)


def performance_profile(scores: dict[str, np.ndarray], reps: int = 2_000, cache_dir: Path | None = None) -> dict:
    from rliable import library as rly

    taus = np.linspace(0.0, 1.0, 41)

    def compute():
        np.random.seed(SEED)
        profiles, cis = rly.create_performance_profile(scores, taus, reps=reps)
        return {"taus": taus, "profiles": profiles, "ci": cis}

    return _cached(cache_dir, {"kind": "profile", "reps": reps, "scores": scores}, compute)


def _improvement(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """P(X > Y) + P(X = Y) / 2 per task, averaged over tasks: the Mann-Whitney U / (n m) that
    rliable's ``probability_of_improvement`` computes, for (..., runs, tasks) stacks at once."""
    greater = (x[..., :, None, :] > y[..., None, :, :]).mean(axis=(-3, -2))
    equal = (x[..., :, None, :] == y[..., None, :, :]).mean(axis=(-3, -2))
    return (greater + 0.5 * equal).mean(axis=-1)


def _resample_runs(x: np.ndarray, reps: int, rng: np.random.Generator) -> np.ndarray:
    """(reps, runs, tasks): runs drawn with replacement within each task (stratified bootstrap)."""
    index = rng.integers(0, x.shape[0], size=(reps, *x.shape))
    return np.take_along_axis(np.broadcast_to(x, (reps, *x.shape)), index, axis=1)


def probability_of_improvement(scores: dict[str, np.ndarray], reference: str, reps: int = 2_000,
                               cache_dir: Path | None = None) -> dict:
    """P(reference > other) for every other algorithm, with 95% percentile CIs from a stratified
    independent bootstrap of both algorithms' runs, as rliable's; vectorised over the bootstrap
    (rliable calls scipy's Mann-Whitney once per task and replicate: 258 s for 9 methods x 8 tasks)."""
    others = [a for a in scores if a != reference]
    if reference not in scores or not others:
        return {}
    pairs = {f"{reference},{o}": (scores[reference], scores[o]) for o in others}

    def compute():
        rng = np.random.default_rng(SEED)
        point, ci = {}, {}
        for pair, (x, y) in pairs.items():
            block = max(1, 4_000_000 // (x.shape[0] * y.shape[0] * x.shape[1]))  # bounded memory
            samples = np.concatenate([_improvement(_resample_runs(x, n, rng), _resample_runs(y, n, rng))
                                      for n in [block] * (reps // block) + [reps % block] if n])
            point[pair] = float(_improvement(x, y))
            ci[pair] = np.percentile(samples, [2.5, 97.5]).reshape(2, 1)
        return {"point": point, "ci": ci}

    return _cached(cache_dir, {"kind": "poi", "reps": reps, "scores": pairs}, compute)


def to_jsonable(result: dict) -> dict:
    return json.loads(json.dumps(result, default=lambda x: np.asarray(x).tolist()))

"""Results: one tidy table built from run directories, for every plot, table and aggregate.

``load_results(root)`` reads every run directory under ``root`` (``.../<task>/<method>/<variant>/
seed=<k>/`` with ``run.json`` and ``eval.csv``) into rows (task, method, variant, seed, status,
env_step, metric, value). ``align`` makes the evaluation grid of each (task, method, variant)
cell rectangular, truncating to the steps all its seeds have and saying what it dropped.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pandas as pd

from bench import rundir
from tasks.errors import BenchError

METRICS = ("success_once", "success_at_end", "return", "length")
KEYS = ["task", "method", "variant", "seed"]


def variant_params(variant: str) -> dict[str, str]:
    """``bet-alpha=0.1`` -> {"alpha": "0.1"}: the ablation overrides a variant name encodes."""
    return dict(part.split("=", 1) for part in variant.split("-") if "=" in part)


def number(text: str) -> float | None:
    try:
        return float(text)
    except ValueError:
        return None


def variant_order(variant: str) -> tuple:
    """Sort key: variants of one ablation family together, numeric values in numeric order."""
    params = variant_params(variant)
    return (tuple(sorted(params)), tuple((number(v) is None, number(v) or 0.0, v) for _, v in sorted(params.items())),
            variant)


RUN_COLUMNS = ["task", "method", "variant", "seed", "status", "error", "evals", "last_step", "run_dir"]


def _scan(root: str | Path) -> list[tuple[dict, list[dict]]]:
    """(run row, its checked evaluation rows) for every run directory under ``root`` and every
    run its sweep manifest names that has not started yet. A damaged run has status
    ``damaged``, its problems as the error, and no evaluations."""
    root = Path(root)
    runs = []
    for run_dir in rundir.find_runs(root):
        state = rundir.inspect(run_dir)
        info = state.info
        identity = _identity_from_path(root, run_dir)
        evals = [] if state.problems else state.evals
        runs.append(({"task": info.get("task", identity[0]), "method": info.get("method", identity[1]),
                      "variant": run_dir.parent.name, "seed": info.get("seed", identity[3]),
                      "status": state.status, "error": state.error, "evals": len(evals),
                      "last_step": int(float(evals[-1]["env_step"])) if evals else None,
                      "run_dir": str(run_dir)}, evals))
    seen = {Path(row["run_dir"]) for row, _ in runs}
    try:
        manifest = rundir.read_sweep(root)["runs"]
    except rundir.Damaged as damage:
        print(f"warning: {damage}; runs not started yet are not counted", file=sys.stderr)
        manifest = []
    for entry in manifest:
        run_dir = rundir.run_path(root, entry["task"], entry["method"], entry["variant"], entry["seed"])
        if run_dir not in seen:
            runs.append(({"task": entry["task"], "method": entry["method"], "variant": entry["variant"],
                          "seed": entry["seed"], "status": "pending", "error": None, "evals": 0, "last_step": None,
                          "run_dir": str(run_dir)}, []))
    return runs


def _identity_from_path(root: Path, run_dir: Path) -> tuple:
    """(task, method, variant, seed) from the layout ``TASK/METHOD/VARIANT/seed=K``, for runs
    whose run.json is unreadable."""
    parts = run_dir.relative_to(root).parts
    if len(parts) < 5:
        return None, None, None, None
    seed = parts[-1].removeprefix("seed=")
    return "/".join(parts[-5:-3]), parts[-3], parts[-2], int(seed) if seed.isdigit() else None


def run_table(root: str | Path) -> pd.DataFrame:
    """One row per run: identity, status, error, evaluations so far, last evaluated step."""
    return pd.DataFrame([row for row, _ in _scan(root)], columns=RUN_COLUMNS)


def load_results(root: str | Path, include_unfinished: bool = True, warn=print) -> pd.DataFrame:
    """The tidy table: one row per run x evaluation step x metric. Damaged runs are left out,
    each named with its reason (``bench status`` lists them; rerunning the sweep repairs them)."""
    from methods.method import all_eval_metrics

    runs = _scan(root)
    if not runs:
        raise BenchError(f"no runs under {root} (expected run directories with run.json)")
    keep = set(METRICS) | set(all_eval_metrics())
    records = []
    for run, evals in runs:
        if run["status"] == "damaged":
            warn(f"warning: left out damaged run {run['error']}", file=sys.stderr)
            continue
        if not include_unfinished and run["status"] != "done":
            continue
        identity = tuple(run[k] for k in KEYS) + (run["status"],)
        for row in evals:
            step = int(float(row["env_step"]))
            records += [identity + (step, m, v) for m, v in row.items() if m in keep and v != ""]
    if not records:
        raise BenchError(f"no evaluations yet under {root}: runs exist but none has evaluated")
    table = pd.DataFrame.from_records(records, columns=KEYS + ["status", "env_step", "metric", "value"])
    table["value"] = pd.to_numeric(table["value"], errors="coerce")
    return table


def align(table: pd.DataFrame, metric: str = "success_once", warn=print) -> pd.DataFrame:
    """(task, method, variant, seed) x env_step, with each cell's grid truncated to the steps
    every one of its seeds has; reports truncations and uneven seed sets."""
    data = table[table.metric == metric]
    if data.empty:
        raise BenchError(f"no {metric} values in these results")
    out = []
    for (task, method, variant), cell in data.groupby(["task", "method", "variant"]):
        grids = {seed: set(g.env_step) for seed, g in cell.groupby("seed")}
        common = set.intersection(*grids.values())
        longest = max(len(g) for g in grids.values())
        if len(common) < longest:
            short = sorted(seed for seed, g in grids.items() if len(g) < longest)
            warn(f"warning: {task} {method} {variant}: truncated to the {len(common)} evaluation steps all "
                 f"{len(grids)} seeds have (seeds {short} have fewer)", file=sys.stderr)
        out.append(cell[cell.env_step.isin(common)])
    aligned = pd.concat(out, ignore_index=True)
    for task, group in aligned.groupby("task"):
        seeds = {k: frozenset(g.seed) for k, g in group.groupby(["method", "variant"])}
        if len(set(seeds.values())) > 1:
            counts = ", ".join(f"{m}/{v}: {len(s)}" for (m, v), s in seeds.items())
            warn(f"warning: {task}: methods have different seed sets ({counts})", file=sys.stderr)
    return aligned.pivot_table(index=KEYS, columns="env_step", values="value")

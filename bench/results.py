"""Results: one tidy table built from run directories, for every plot, table and aggregate.

``load_results(root)`` reads every run directory under ``root`` (``.../<task>/<method>/<variant>/
seed=<k>/`` with ``run.json`` and ``eval.csv``) into rows (task, method, variant, seed, status,
env_step, metric, value). ``align`` makes the evaluation grid of each (task, method, variant)
cell rectangular, truncating to the steps all its seeds have and saying what it dropped.

Runs whose resolved configs differ never share a row: where one (task, method, variant) holds
runs of several configs (a results root with several sweeps, such as the quickstart's and a
study's), each config becomes its own variant, ``VARIANT@<config hash>``, and a warning says so.
"""

from __future__ import annotations

import hashlib
import json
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

# Packages whose version changes a run's numbers (physics, kernels): runs made with different
# ones are not the same experiment, though their configs agree.
VERSIONED = ("torch", "mujoco", "mani-skill", "gymnasium-robotics")
UNRECORDED = "unrecorded"


def version_mix(records: list[dict | None]) -> dict[str, list[str]]:
    """The packages of ``VERSIONED`` that ``records`` (each a run's recorded package versions,
    run.json's ``provenance.packages``; None for a run that records none) hold in more than one
    version: for each, every record's version in order, ``"unrecorded"`` where a record lacks
    it and ``"not installed"`` where the run had none. Unrecorded is not a second version."""
    mix = {}
    for name in VERSIONED:
        versions = [UNRECORDED if not record or name not in record else record[name] or "not installed"
                    for record in records]
        if len(set(versions) - {UNRECORDED}) > 1:
            mix[name] = versions
    return mix

def _section_defaults(method: str | None) -> dict[str, dict]:
    """Each config section's current defaults, JSON-normalised (a stored run lacks the options
    added after it ran, which is the same as their defaults)."""
    from methods.config import to_dict
    from methods.engine import EngineConfig
    from methods.method import get_method
    from methods.ppo import PPOConfig
    from methods.sac import SACConfig

    defaults = {"engine": EngineConfig(), "sac": SACConfig(), "ppo": PPOConfig()}
    try:
        defaults["method"] = get_method(method).Config()
    except Exception:  # a plugin's method that is not loaded: compare its options as stored
        pass
    return {name: json.loads(json.dumps(to_dict(value), default=str)) for name, value in defaults.items()}


def config_hash(stored: dict) -> str | None:
    """A run's resolved config (config.json) without its seed, its budget and options at their
    defaults, as a short hash; None if absent."""
    config = json.loads(json.dumps(stored.get("config") or {}, default=str))
    if not config:
        return None
    config.pop("seed", None)
    # the budget is not part of it: a run extended to more steps continues exactly as one asked
    # for them from the start, so a shorter run is a longer one's beginning (``align`` truncates)
    config.get("engine", {}).pop("total_steps", None)
    if config.get("backbone", "sac") == "sac":
        config.pop("ppo", None)  # the settings of a core the run does not use
    for key, default in (("backbone", "sac"), ("base_rollout", None), ("obs_mode", "state"),
                         ("rl_encoder", "frozen")):  # added later
        if config.get(key, default) == default:
            config.pop(key, None)
    for name, defaults in _section_defaults(config.get("method_name")).items():
        section = config.get(name)
        if isinstance(section, dict):
            config[name] = {k: v for k, v in section.items() if k not in defaults or defaults[k] != v}
    payload = {"config": config, "base_checkpoint": stored.get("base_checkpoint")}
    return hashlib.sha1(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:6]


def scan_runs(root: str | Path) -> list[tuple[dict, list[dict]]]:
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
                      "run_dir": str(run_dir), "config": config_hash(state.config),
                      "packages": (info.get("provenance") or {}).get("packages")}, evals))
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
                          "run_dir": str(run_dir), "config": None, "packages": None}, []))
    return _split_configs(runs)


def _split_configs(runs: list[tuple[dict, list[dict]]], warn=print) -> list[tuple[dict, list[dict]]]:
    """Give each config of a (task, method, variant) holding several its own variant name."""
    configs: dict[tuple, dict[str, int]] = {}
    for row, _ in runs:
        if row["config"] is not None:
            cell = configs.setdefault((row["task"], row["method"], row["variant"]), {})
            cell[row["config"]] = cell.get(row["config"], 0) + 1
    for (task, method, variant), cell in configs.items():
        if len(cell) > 1:
            parts = ", ".join(f"{variant}@{h} ({n} run{'s' * (n > 1)})" for h, n in sorted(cell.items()))
            warn(f"warning: {task} {method} {variant}: runs of {len(cell)} different configs, kept apart as "
                 f"{parts}", file=sys.stderr)
    for row, _ in runs:
        cell = configs.get((row["task"], row["method"], row["variant"]), {})
        if len(cell) > 1 and row["config"] is not None:
            row["variant"] = f"{row['variant']}@{row['config']}"
    return runs


def sweeps(root: str | Path) -> list[Path]:
    """The sweeps under ``root``: ``root`` itself if it is one (it holds sweep.json), else every
    outermost directory below it that holds a sweep.json; ``[root]`` when there are none."""
    root = Path(root)
    if (root / rundir.SWEEP).exists():
        return [root]
    found = sorted(p.parent for p in root.rglob(rundir.SWEEP))
    outermost = [d for d in found if not any(o != d and o in d.parents for o in found)]
    return outermost or [root]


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
    return pd.DataFrame([row for row, _ in scan_runs(root)], columns=RUN_COLUMNS)


def load_results(root: str | Path, include_unfinished: bool = True, warn=print) -> pd.DataFrame:
    """The tidy table: one row per run x evaluation step x metric. Damaged runs are left out,
    each named with its reason (``bench status`` lists them; rerunning the sweep repairs them).
    ``table.attrs["version_mix"]``: ``version_mix`` of the runs it pools."""
    from methods.method import all_eval_metrics

    runs = scan_runs(root)
    if not runs:
        raise BenchError(f"no runs under {root} (expected run directories with run.json)")
    keep = set(METRICS) | set(all_eval_metrics())
    records, packages = [], []
    for run, evals in runs:
        if run["status"] == "damaged":
            warn(f"warning: left out damaged run {run['error']}", file=sys.stderr)
            continue
        if not include_unfinished and run["status"] != "done":
            continue
        identity = tuple(run[k] for k in KEYS) + (run["status"],)
        if evals:
            packages.append(run["packages"])
        for row in evals:
            step = int(float(row["env_step"]))
            records += [identity + (step, m, v) for m, v in row.items() if m in keep and v != ""]
    if not records:
        raise BenchError(f"no evaluations yet under {root}: runs exist but none has evaluated")
    table = pd.DataFrame.from_records(records, columns=KEYS + ["status", "env_step", "metric", "value"])
    table["value"] = pd.to_numeric(table["value"], errors="coerce")
    table.attrs["version_mix"] = version_mix(packages)  # small: pandas copies attrs along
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

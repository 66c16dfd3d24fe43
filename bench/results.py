"""Results: one tidy table built from run directories, for every plot, table and aggregate.

``load_results(root)`` reads every run directory under ``root`` (``.../<task>/<method>/<variant>/
seed=<k>/`` with ``run.json`` and ``eval.csv``) into rows (task, method, variant, seed, status,
env_step, metric, value). ``align`` makes the evaluation grid of each (task, method, variant)
cell rectangular, truncating to the steps all its seeds have and saying what it dropped.
"""

from __future__ import annotations

import csv
import json
import os
import socket
import sys
import time
from pathlib import Path

import pandas as pd

from tasks.errors import BenchError

METRICS = ("success_once", "success_at_end", "return", "length")
STALE_SECONDS = 1800  # a "running" run whose files have not changed for this long was probably killed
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


def find_runs(root: str | Path) -> list[Path]:
    root = Path(root)
    if not root.exists():
        raise BenchError(f"results directory not found: {root}")
    return sorted(p.parent for p in root.rglob("run.json") if ".submitit" not in p.parts)


RUN_COLUMNS = ["task", "method", "variant", "seed", "status", "error", "evals", "last_step", "run_dir"]


def _scan(root: str | Path) -> list[tuple[dict, list[dict]]]:
    """(run row, its evaluation rows) for every run directory and every run the sweep manifest
    names that has not started yet; each eval.csv is read once."""
    runs = []
    for run_dir in find_runs(root):
        info = _read_info(run_dir)
        if info is None:
            continue
        status = "done" if (run_dir / "DONE").exists() else info.get("status", "pending")
        if status == "running":
            status = _running_or_not(info, run_dir)
        evals = _read_eval(run_dir)
        runs.append(({"task": info.get("task"), "method": info.get("method"), "variant": run_dir.parent.name,
                      "seed": info.get("seed"), "status": status, "error": info.get("error"), "evals": len(evals),
                      "last_step": max(int(float(r["env_step"])) for r in evals) if evals else None,
                      "run_dir": str(run_dir)}, evals))
    seen = {Path(row["run_dir"]) for row, _ in runs}
    for task, method, variant, seed in _manifest_runs(Path(root)):
        run_dir = Path(root) / task / method / variant / f"seed={seed}"
        if run_dir not in seen:
            runs.append(({"task": task, "method": method, "variant": variant, "seed": seed, "status": "pending",
                          "error": None, "evals": 0, "last_step": None, "run_dir": str(run_dir)}, []))
    return runs


def run_table(root: str | Path) -> pd.DataFrame:
    """One row per run: identity, status, error, evaluations so far, last evaluated step."""
    return pd.DataFrame([row for row, _ in _scan(root)], columns=RUN_COLUMNS)


def _manifest_runs(root: Path) -> list[tuple[str, str, str, int]]:
    """(task, method, variant, seed) of every run ``bench run`` asked for in ``root/sweep.json``."""
    try:
        runs = json.loads((root / "sweep.json").read_text()).get("runs", [])
    except (OSError, json.JSONDecodeError):
        return []
    out = []
    for args in runs:
        try:
            run_dir = Path(args[args.index("--out") + 1])
            out.append((args[1], args[args.index("--method") + 1], run_dir.parent.name,
                        int(args[args.index("--seed") + 1])))
        except (ValueError, IndexError):
            continue
    return out


def _read_info(run_dir: Path) -> dict | None:
    try:
        return json.loads((run_dir / "run.json").read_text())
    except (OSError, json.JSONDecodeError):
        return None


def run_state(run_dir: Path) -> tuple[str, str | None]:
    """(pending | running | done | failed | interrupted, error), as the run directory says."""
    if (run_dir / "DONE").exists():
        return "done", None
    info = _read_info(run_dir)
    return ("pending", None) if info is None else (info.get("status", "pending"), info.get("error"))


def _alive(info: dict, run_dir: Path) -> bool | None:
    """Whether the run's process is alive; None when it cannot be told (another host, no pid)."""
    pid, host = info.get("pid"), info.get("provenance", {}).get("host")
    if not pid or host != socket.gethostname():
        return None
    return _is_bench_process(int(pid), run_dir)


def _running_or_not(info: dict, run_dir: Path) -> str:
    """A run that says "running" but cannot have said otherwise (kill -9, node lost): on this
    host its process is checked (``killed``); elsewhere, files unchanged for 30 min (``stale``).
    Rerunning the sweep resumes either."""
    alive = _alive(info, run_dir)
    if alive is None:
        return "stale" if time.time() - _last_write(run_dir) > STALE_SECONDS else "running"
    return "running" if alive else "killed"


def is_live(run_dir: Path) -> bool:
    """Whether a process on this host is running this run now."""
    info = _read_info(run_dir)
    return info is not None and info.get("status") == "running" and bool(_alive(info, run_dir))


def _is_bench_process(pid: int, run_dir: Path) -> bool:
    """Whether ``pid`` is a bench process working on ``run_dir`` (its --out names it)."""
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return False
    return pid != os.getpid() and b"bench" in cmdline and "/".join(run_dir.parts[-3:]).encode() in cmdline


def _last_write(run_dir: Path) -> float:
    paths = [run_dir / n for n in ("run.json", "train.csv", "eval.csv", "checkpoints/last.pt")]
    return max((p.stat().st_mtime for p in paths if p.exists()), default=0.0)


def _read_eval(run_dir: Path) -> list[dict]:
    try:  # written whole (temp file + rename), so never half a file
        with open(run_dir / "eval.csv", newline="") as f:
            return list(csv.DictReader(f))
    except OSError:
        return []


def load_results(root: str | Path, include_unfinished: bool = True) -> pd.DataFrame:
    """The tidy table: one row per run x evaluation step x metric."""
    runs = _scan(root)
    if not runs:
        raise BenchError(f"no runs under {root} (expected run directories with run.json)")
    records = []
    for run, evals in runs:
        if not include_unfinished and run["status"] != "done":
            continue
        identity = tuple(run[k] for k in KEYS) + (run["status"],)
        for row in evals:
            step = int(float(row["env_step"]))
            records += [identity + (step, m, v) for m, v in row.items() if m in METRICS or m.startswith("jsrl_h")]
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

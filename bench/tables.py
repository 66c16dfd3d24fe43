"""Summary tables of a sweep: per task, method and variant, base -> final success, best, area
under the curve and steps to reach a threshold, or the seed-mean curve itself (``curves``); as
markdown, LaTeX, CSV or JSON."""

from __future__ import annotations

import json
import re
from collections import Counter
from pathlib import Path

import numpy as np
import pandas as pd

from bench import rundir
from bench.results import UNRECORDED, align, variant_order
from tasks.errors import BenchError

FORMATS = ("markdown", "latex", "csv", "json")


def summary(table: pd.DataFrame, metric: str = "success_once", threshold: float = 0.8, warn=print,
            last: int = 1) -> pd.DataFrame:
    """One row per (task, method, variant) from the aligned curves of ``metric``; a run's final
    value is the mean of its ``last`` evaluations (1: the final one; more smooths one
    evaluation's noise, as the final performance of RL papers often is)."""
    if last < 1:
        raise BenchError(f"--last must be >= 1, got {last}")
    curves = align(table, metric, warn=warn)
    rows = []
    for (task, method, variant), cell in curves.groupby(level=["task", "method", "variant"]):
        cell = cell.dropna(axis=1, how="all")
        steps = np.asarray(cell.columns, dtype=float)
        values = cell.to_numpy(dtype=float)
        final = values[:, -min(last, values.shape[1]):].mean(1)
        span = steps[-1] - steps[0]
        auc = np.trapz(values, steps, axis=1) / span if span > 0 else values[:, 0]
        reach = [steps[np.argmax(v >= threshold)] if (v >= threshold).any() else np.nan for v in values]
        rows.append({"task": task, "method": method, "variant": variant, "seeds": len(values),
                     "base": float(values[:, 0].mean()), "final_mean": float(final.mean()),
                     # the sample std (ddof 1, as rliable users expect); one seed has none
                     "final_std": float(final.std(ddof=1)) if len(final) > 1 else float("nan"),
                     "best": float(values.max(1).mean()),
                     "auc": float(auc.mean()), f"steps_to_{threshold:g}": float(np.nanmedian(reach))
                     if not np.isnan(reach).all() else None,
                     "reached": int(np.sum(~np.isnan(reach))), "last_step": int(steps[-1]),
                     "final_of": min(last, values.shape[1]), "slope_per_10k": _late_slope(steps, values)})
    rows.sort(key=lambda r: (r["task"], r["method"], variant_order(r["variant"])))
    return pd.DataFrame(rows)


def version_warning(table: pd.DataFrame, root) -> str | None:
    """One line where the runs ``table`` pools (``load_results``) were made with different
    versions of a package that changes the numbers, each version with its run count; None
    where they agree."""
    parts = []
    for name, versions in (table.attrs.get("version_mix") or {}).items():
        counts = sorted(Counter(versions).items(), key=lambda item: _version_key(item[0]))
        parts.append(f"{name} versions (" + ", ".join(f"{v}: {n} run{'s' * (n != 1)}" for v, n in counts) + ")")
    if not parts:
        return None
    return (f"bench table: {root} pools runs made with different {' and '.join(parts)}; "
            "compare within one version or rerun")


def _version_key(version: str) -> tuple:
    """4.2.0 before 4.10.0; "unrecorded" and "not installed" last."""
    pieces = tuple((int(p), "") if p.isdigit() else (-1, p) for p in re.split(r"(\d+)", version) if p)
    return (version in (UNRECORDED, "not installed"), pieces)


def _late_slope(steps: np.ndarray, values: np.ndarray, points: int = 3) -> float:
    """Least-squares slope of the seed-mean curve over its last ``points`` evaluations, in success
    per 10k env steps: near 0 where the curve has flattened at the budget (NaN: too few points)."""
    if len(steps) < points:
        return float("nan")
    return float(np.polyfit(steps[-points:], values[:, -points:].mean(0), 1)[0] * 10_000)


def curves(table: pd.DataFrame, metric: str = "success_once", warn=print) -> pd.DataFrame:
    """One row per (task, method, variant): the seed count and the mean over seeds at each
    evaluation step (columns ``env_step`` values)."""
    aligned = align(table, metric, warn=warn)
    grouped = aligned.groupby(level=["task", "method", "variant"])
    frame = grouped.mean().round(3)
    frame.insert(0, "seeds", grouped.size())
    frame = frame.reset_index()
    order = sorted(range(len(frame)), key=lambda i: (frame.task[i], frame.method[i], variant_order(frame.variant[i])))
    return frame.iloc[order].reset_index(drop=True)


def render_curves(frame: pd.DataFrame, fmt: str) -> str:
    if fmt in ("json", "csv"):
        return machine_readable(frame.rename(columns=str), fmt)
    steps = [c for c in frame.columns if c not in ("task", "method", "variant", "seeds")]
    pretty = frame[["task", "method", "variant", "seeds"]].rename(columns={"seeds": "n"})
    in_k = all(int(step) % 1000 == 0 for step in steps)
    for step in steps:
        label = f"{int(step) // 1000}k" if in_k and step else str(step)
        pretty[label] = frame[step].map(lambda v: "" if v != v else f"{v:.2f}")
    return markdown(pretty) if fmt == "markdown" else pretty.to_latex(index=False, escape=True)


def final_label(frame: pd.DataFrame) -> str:
    last = int(frame.final_of.max()) if len(frame) else 1
    return "base -> final ± sd" if last == 1 else f"base -> mean of last {last} ± sd"


def json_records(frame: pd.DataFrame) -> list[dict]:
    """The frame's rows for ``json.dumps``, NaN as null (JSON has no NaN)."""
    return frame.astype(object).where(frame.notna(), None).to_dict(orient="records")


def machine_readable(frame: pd.DataFrame, fmt: str) -> str:
    """The frame as JSON records (NaN as null) or CSV, for scripts."""
    return json.dumps(json_records(frame), indent=2) if fmt == "json" else frame.to_csv(index=False)


def ratio_text(ratios: pd.Series) -> pd.Series:
    """Ratios as "1.17x", blank where NaN (no reference to divide by)."""
    return ratios.map(lambda r: "" if pd.isna(r) else f"{r:.2f}x")


def markdown(pretty: pd.DataFrame) -> str:
    """A frame of display strings as a GitHub markdown table (what study READMEs paste)."""
    header = "| " + " | ".join(pretty.columns) + " |"
    sep = "|" + "|".join("---" for _ in pretty.columns) + "|"
    lines = ["| " + " | ".join(str(v) for v in row) + " |" for row in pretty.itertuples(index=False)]
    return "\n".join([header, sep, *lines]) + "\n"


def render(frame: pd.DataFrame, fmt: str, threshold: float = 0.8) -> str:
    if fmt in ("json", "csv"):
        return machine_readable(frame, fmt)
    reach = f"steps_to_{threshold:g}"
    pretty = pd.DataFrame({
        "task": frame.task, "method": frame.method, "variant": frame.variant,
        final_label(frame): [f"{b:.2f} -> {m:.2f} ± {s:.2f}" if s == s else f"{b:.2f} -> {m:.2f}"
                             for b, m, s in zip(frame.base, frame.final_mean, frame.final_std)],
        "slope / 10k": [f"{v:+.3f}" if v == v else "-" for v in frame.slope_per_10k],
        "n": frame.seeds, "best": frame.best.map("{:.2f}".format), "AUC": frame.auc.map("{:.2f}".format),
        f"steps to {threshold:g}": [f"{v:,.0f} ({r}/{n})" if v == v and v is not None else f"never (0/{n})"
                                    for v, r, n in zip(frame[reach], frame.reached, frame.seeds)],
    })
    if fmt == "latex":
        return pretty.to_latex(index=False, escape=True).replace("±", r"$\pm$")
    return markdown(pretty)


# A log window in which a part of the loop took this many times its usual time, and a minute
# more, was a stopped run (SIGSTOP while a benchmark had the machine), not a busy machine:
# sharing two cores among six processes costs 3x.
PAUSE_FACTOR, PAUSE_MIN_SECONDS = 5.0, 60.0
SECTIONS = ("collect", "update", "eval")


def paused_seconds(train_csv: Path) -> dict[str, float]:
    """Seconds a run spent stopped, per part of the loop (collect, update, eval, other), read
    from its training log's windows: collecting, updating and the rest are compared per env
    step with the run's median window, an evaluation with the run's median evaluation; where a
    part exceeds ``PAUSE_FACTOR`` times that and ``PAUSE_MIN_SECONDS``, all it took beyond the
    usual counts as paused. The record itself stays as it is."""
    marks: dict[tuple[float, float], dict[str, float]] = {}  # (env_step, wall) of each log row -> its section clocks
    try:
        rows = rundir.read_csv_rows(train_csv, rundir.TRAIN_COLUMNS, finite=rundir.TRAIN_COLUMNS[:2])
    except (OSError, rundir.Damaged):
        return {}  # no log to read pauses from: the run is timed as recorded
    for row in rows:
        if row["key"] in {f"{k}_seconds" for k in SECTIONS}:
            mark = marks.setdefault((float(row["env_step"]), float(row["wall_time"])), {})
            mark[row["key"].removesuffix("_seconds")] = float(row["value"])
    windows, before = [], (0.0, 0.0, dict.fromkeys(SECTIONS, 0.0))
    for (step, wall), clocks in marks.items():
        if set(clocks) != set(SECTIONS):
            continue
        spent = {k: clocks[k] - before[2][k] for k in SECTIONS}
        spent["other"] = (wall - before[1]) - sum(spent.values())
        windows.append((step - before[0], spent))
        before = (step, wall, clocks)
    windows = [(steps, spent) for steps, spent in windows if steps > 0]  # an offline phase has no env steps to scale by
    paused = {}
    for part in (*SECTIONS, "other"):
        if part == "eval":  # per evaluation, not per env step
            costs = [(1.0, spent[part]) for _, spent in windows if spent[part] > 0]
        else:
            costs = [(steps, spent[part]) for steps, spent in windows]
        if not costs:
            continue
        usual = float(np.median([t / n for n, t in costs]))
        excess = sum(t - usual * n for n, t in costs if t > PAUSE_FACTOR * usual * n and t - usual * n > PAUSE_MIN_SECONDS)
        if excess > 0:
            paused[part] = excess
    return paused


def timing(root, warn=print) -> pd.DataFrame:
    """Wall-clock cost per (task, method, variant) from the done runs' own records (run.json's
    summary): seconds per 1k env steps, mean and std over seeds, split into collecting (env and
    base), updating and evaluating, and the env-steps/s of the training loop; with the CPU model
    the runs recorded. Runs that shared a machine with others are timed as they ran; the time a
    run spent stopped (``paused_seconds``) is left out, and the table says how much."""
    from bench.results import scan_runs

    rows = []
    for run, _ in scan_runs(root):
        if run["status"] != "done":
            continue
        info = rundir.read_json(Path(run["run_dir"]) / rundir.INFO)
        summary = info.get("summary") or {}
        steps, wall = summary.get("env_steps"), summary.get("wall_time")
        if not steps or wall is None:
            continue
        paused = paused_seconds(Path(run["run_dir"]) / rundir.TRAIN)
        seconds = {k: summary.get("seconds", {}).get(k, 0.0) - paused.get(k, 0.0) for k in SECTIONS}
        loop = seconds["collect"] + seconds["update"]
        rows.append({"task": run["task"], "method": run["method"], "variant": run["variant"],
                     "s_per_1k": 1000 * (wall - sum(paused.values())) / steps,
                     **{f"{k}_per_1k": 1000 * seconds[k] / steps for k in SECTIONS},
                     "loop_sps": steps / loop if paused and loop > 0 else summary.get("env_steps_per_s"),
                     "paused_seconds": sum(paused.values()), "cpu": (info.get("provenance") or {}).get("cpu", "?")})
    if not rows:
        raise BenchError(f"no done runs with a recorded wall time under {root}")
    frame = pd.DataFrame(rows)
    cols = ["s_per_1k", "collect_per_1k", "update_per_1k", "eval_per_1k", "loop_sps"]
    grouped = frame.groupby(["task", "method", "variant"])
    out = grouped[cols].mean()
    out.insert(0, "seeds", grouped.size())
    out.insert(2, "s_per_1k_std", grouped["s_per_1k"].std(ddof=1))  # sample sd, as the summary's; one run: none
    out["paused_runs"] = grouped["paused_seconds"].agg(lambda p: int((p > 0).sum()))
    out["paused_seconds"] = grouped["paused_seconds"].sum()
    out["cpu"] = grouped["cpu"].agg(lambda c: ", ".join(sorted(set(c))))
    out = out.reset_index()
    reference = out[out.method == "policy_decorator"].groupby("task").s_per_1k.mean()
    out["vs_policy_decorator"] = out.s_per_1k / out.task.map(reference)  # NaN in a task without it
    order = sorted(range(len(out)), key=lambda i: (out.task[i], out.method[i], variant_order(out.variant[i])))
    return out.iloc[order].reset_index(drop=True)


def render_timing(frame: pd.DataFrame, fmt: str) -> str:
    if fmt in ("json", "csv"):
        return machine_readable(frame, fmt)
    pretty = pd.DataFrame({
        "task": frame.task, "method": frame.method, "variant": frame.variant, "n": frame.seeds,
        "s / 1k env steps": [f"{m:.1f} ± {s:.1f}" if s == s else f"{m:.1f}" for m, s in zip(frame.s_per_1k, frame.s_per_1k_std)],
        "x policy_decorator": ratio_text(frame.vs_policy_decorator),
        "collect": frame.collect_per_1k.map("{:.1f}".format), "update": frame.update_per_1k.map("{:.1f}".format),
        "eval": frame.eval_per_1k.map("{:.1f}".format), "loop env-steps/s": frame.loop_sps.map("{:.0f}".format),
        "stopped, left out": [f"{s:,.0f} s in {r}/{n}" if r else "" for s, r, n in
                              zip(frame.paused_seconds, frame.paused_runs, frame.seeds)],
        "cpu": frame.cpu,
    })
    if fmt == "latex":
        return pretty.to_latex(index=False, escape=True).replace("±", r"$\pm$")
    return markdown(pretty)


def intervals(table: pd.DataFrame, metric: str = "success_once", reference: str = "policy_decorator",
              threshold: float = 0.8, reps: int = 2_000, cache_dir: Path | None = None, warn=print,
              last: int = 1) -> pd.DataFrame:
    """One row per algorithm (``method`` or ``method/variant``, as the aggregate figures name
    them): IQM and mean of the final success (each run's mean of its ``last`` evaluations, as
    ``summary``) with 95% stratified-bootstrap CIs (rliable's
    estimators, ``bench.aggregate``), the probability that ``reference`` improves on it, and
    sample efficiency: the median env steps at which a run first reaches its own step-0
    success (the base's, for methods on a base) after step 0 (0 for the base itself), and
    ``threshold`` (step 0 included, as ``summary``)."""
    from bench import aggregate

    curves = align(table, metric, warn=warn)
    full, tasks, steps = aggregate.score_arrays(curves, final_only=False)
    if last < 1:
        raise BenchError(f"--last must be >= 1, got {last}")
    last = min(last, len(steps))
    final = {name: scores[:, :, -last:].mean(-1) for name, scores in full.items()}  # last 1: final_only=True's
    est = aggregate.interval_estimates(final, reps=reps, cache_dir=cache_dir)
    ref = next((n for n in final if n.split("/")[0] == reference), None)
    poi = aggregate.probability_of_improvement(final, ref, reps=reps, cache_dir=cache_dir) if ref else {}
    grid = np.asarray(steps, dtype=float)

    def first(values: np.ndarray, level: np.ndarray) -> list[float]:
        later = values[:, 1:] >= level[:, None]
        return [grid[1:][row.argmax()] if row.any() else np.nan for row in later]

    rows = []
    for name, scores in final.items():
        runs = full[name].reshape(-1, len(steps))  # (runs x tasks, steps)
        learns = name.split("/")[0] != "base"  # the base alone is at its own success from the start
        to_base = first(runs, runs[:, 0]) if learns else [0.0] * len(runs)
        to_threshold = [grid[row.argmax()] if row.any() else np.nan for row in runs >= threshold]  # as ``summary``
        point, ci = est["point"][name], est["ci"][name]
        key = f"{ref},{name}"
        rows.append({"algorithm": name, "tasks": len(tasks), "runs": scores.shape[0],
                     "iqm": point[0], "iqm_low": ci[0][0], "iqm_high": ci[1][0],
                     "mean": point[1], "mean_low": ci[0][1], "mean_high": ci[1][1],
                     "p_improvement": poi["point"][key] if key in poi.get("point", {}) else None,
                     "p_low": float(poi["ci"][key][0][0]) if key in poi.get("ci", {}) else None,
                     "p_high": float(poi["ci"][key][1][0]) if key in poi.get("ci", {}) else None,
                     "steps_to_base": _median(to_base), "reached_base": int(np.sum(~np.isnan(to_base))),
                     f"steps_to_{threshold:g}": _median(to_threshold),
                     "reached_threshold": int(np.sum(~np.isnan(to_threshold)))})
    frame = pd.DataFrame(rows).sort_values("iqm", ascending=False, kind="stable").reset_index(drop=True)
    frame.attrs.update(reference=ref, threshold=threshold, final_of=last)
    return frame


def _median(values: list[float]) -> float | None:
    return None if np.isnan(values).all() else float(np.nanmedian(values))


def render_intervals(frame: pd.DataFrame, fmt: str) -> str:
    if fmt in ("json", "csv"):
        return machine_readable(frame, fmt)
    ref, threshold = frame.attrs.get("reference"), frame.attrs.get("threshold", 0.8)
    n = frame.runs * frame.tasks

    def steps(values, reached):
        return [f"{v:,.0f} ({r}/{k})" if v is not None and v == v else f"never (0/{k})"
                for v, r, k in zip(values, reached, n)]

    last = frame.attrs.get("final_of", 1)
    of = "" if last == 1 else f" of last {last}"
    pretty = pd.DataFrame({
        "rank": range(1, len(frame) + 1), "algorithm": frame.algorithm, "runs": n,
        f"IQM{of} [95% CI]": [f"{m:.2f} [{lo:.2f}, {hi:.2f}]" for m, lo, hi in zip(frame.iqm, frame.iqm_low, frame.iqm_high)],
        f"mean{of} [95% CI]": [f"{m:.2f} [{lo:.2f}, {hi:.2f}]"
                          for m, lo, hi in zip(frame["mean"], frame.mean_low, frame.mean_high)],
        f"P({ref} > it) [95% CI]" if ref else "P(improvement)": [
            "" if p is None or p != p else f"{p:.2f} [{lo:.2f}, {hi:.2f}]"
            for p, lo, hi in zip(frame.p_improvement, frame.p_low, frame.p_high)],
        "steps to its step-0 success": steps(frame.steps_to_base, frame.reached_base),
        f"steps to {threshold:g}": steps(frame[f"steps_to_{threshold:g}"], frame.reached_threshold),
    })
    if fmt == "latex":
        return pretty.to_latex(index=False, escape=True)
    return markdown(pretty)

"""Figures of a sweep in the paper's style, each written as PNG and PDF.

- ``curves``: success vs env steps per task (one panel each, one legend), mean +- std over
  seeds, the base's step-0 success dashed;
- ``final``: final success per task and method, bars with every seed as a dot;
- ``ablation_<param>``: for a method run over a numeric grid of one parameter (``--ablation
  alpha`` or ``H``), success curves per value, as in the paper's alpha and H figures;
- ``ablation_H_alpha``: for a 2-D grid (``--ablation alpha_H``), heatmaps of final success per
  task, each cell with its seed count;
- ``ablation``: final success per variant, for the other ablations (components, actor and
  critic inputs);
- ``aggregate``, ``iqm_curve``, ``profile``, ``improvement``: rliable aggregates over tasks
  (IQM / mean / median / optimality gap with 95% CIs, IQM vs steps, performance profile,
  probability that Policy Decorator improves on each other method); ``aggregate_<suite>``
  the same intervals per suite (ManiSkill, Adroit) when a sweep spans several.
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.ticker import FuncFormatter  # noqa: E402

from bench import aggregate  # noqa: E402
from bench.results import number, variant_params  # noqa: E402

REFERENCE = "policy_decorator"  # default method listed first and compared with the others (--reference)


def _save(fig, out: Path, name: str) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / f"{name}.png", out / f"{name}.pdf"]
    for path in paths:
        tmp = path.with_name(path.stem + ".tmp" + path.suffix)
        fig.savefig(tmp, dpi=130, bbox_inches="tight")
        tmp.replace(path)
    plt.close(fig)
    return paths


def _tasks(n: int) -> str:
    return f"{n} task" + ("" if n == 1 else "s")


def _label(method: str, variant: str, many_variants: bool) -> str:
    return f"{method} ({variant})" if many_variants else method


def _algorithms(curves: pd.DataFrame) -> list[tuple[str, str, str]]:
    """(method, variant, label) in a stable order, Policy Decorator first."""
    pairs = sorted(set(zip(curves.index.get_level_values("method"), curves.index.get_level_values("variant"))),
                   key=lambda p: (p[0] != REFERENCE, p))
    counts = pd.Series([m for m, _ in pairs]).value_counts()
    usual = pd.Series([v for _, v in pairs]).mode()[0]  # a method on another variant says which
    return [(m, v, _label(m, v, counts[m] > 1 or v != usual)) for m, v in pairs]


def _colors(labels: list[str]) -> dict[str, tuple]:
    cmap = plt.get_cmap("tab10" if len(labels) <= 10 else "tab20")  # no colour twice
    return {label: cmap(i % cmap.N) for i, label in enumerate(labels)}


def _legend_inches(labels: list[str]) -> float:
    """The width a legend of ``labels`` beside the axes takes, at matplotlib's default font size."""
    return 0.6 + 0.075 * max(len(label) for label in labels)


def _cell(curves: pd.DataFrame, task: str, method: str, variant: str) -> pd.DataFrame | None:
    """The seeds x steps curves of one (task, method, variant), or None if it has none."""
    try:
        cell = curves.xs((task, method, variant), level=["task", "method", "variant"]).dropna(axis=1, how="all")
    except KeyError:
        return None
    return cell if cell.size else None


def curves_figure(curves: pd.DataFrame, out: Path) -> list[Path]:
    return _save(build_curves(curves), out, "curves")


def build_curves(curves: pd.DataFrame, algos: list[tuple[str, str, str]] | None = None,
                 colors: dict[str, tuple] | None = None, title: str | None = None):
    """The success-curve figure: one panel per task (extra grid cells switched off); ``algos``
    (method, variant, label) picks and orders the lines, default every cell."""
    tasks = sorted(curves.index.get_level_values("task").unique())
    algos = algos or _algorithms(curves)
    colors = colors or _colors([a[2] for a in algos])
    cols = min(4, len(tasks))
    rows = math.ceil(len(tasks) / cols)
    # one panel keeps its legend at its side (the figure widened for it; the dashed base line's label too)
    legend_width = _legend_inches([a[2] for a in algos] + ["base policy (step 0)"]) if cols == 1 else 0.0
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols + legend_width, 3.3 * rows), squeeze=False)
    for ax, task in zip(axes.flat, tasks):
        task_rows = curves.xs(task, level="task")
        for method, variant, label in algos:
            cell = _cell(curves, task, method, variant)
            if cell is None:
                continue
            steps = np.asarray(cell.columns, dtype=float)
            mean, std = cell.mean().to_numpy(), cell.std(ddof=1).fillna(0).to_numpy()  # sample sd; one seed: no band
            ax.plot(steps, mean, color=colors[label], label=label, lw=1.8)
            # a success rate's band stays in [0, 1] where seeds split (0 and 1: sd 0.7)
            ax.fill_between(steps, np.clip(mean - std, 0, 1), np.clip(mean + std, 0, 1), color=colors[label],
                            alpha=0.18, lw=0)
        starts = task_rows.iloc[:, 0].groupby(level=["method", "variant"]).mean()
        # one base line only where every curve starts from the same base (the fine-tuners' modified
        # base starts elsewhere) and the base's own curve is not drawn
        if not any(method == "base" for method, _, _ in algos) and np.ptp(starts.to_numpy()) < 1e-9:
            ax.axhline(starts.iloc[0], ls="--", color="0.35", lw=1.2, label="base policy (step 0)")
        ax.set_title(task, fontsize=11)
        ax.set_ylim(-0.03, 1.03)
        ax.set_xlabel("env steps")
        ax.set_ylabel("success rate")
        ax.grid(alpha=0.3)
        ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: _short_number(x)))
    for ax in list(axes.flat)[len(tasks):]:
        ax.axis("off")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    if cols == 1:  # one panel: the legend beside it (below, its columns would outgrow the panel)
        axes.flat[0].legend(handles, labels, loc="upper left", bbox_to_anchor=(1.0, 1.0), frameon=False)
    else:
        ncol = min(len(labels), 2 * cols + 1, 5)  # a legend no wider than the panels
        fig.legend(handles, labels, loc="lower center", ncol=ncol, frameon=False,
                   bbox_to_anchor=(0.5, -0.02 - 0.06 * math.ceil(len(labels) / ncol) / rows))
    if title:
        fig.suptitle(title, fontsize=12)
    fig.tight_layout()
    return fig


def _short_number(value: float) -> str:
    for scale, suffix in ((1e6, "M"), (1e3, "k")):
        if abs(value) >= scale:
            return f"{value / scale:g}{suffix}"
    return f"{value:g}"


def _value_label(key: str, value: float) -> str:
    return f"α = {value:g}" if key == "alpha" else f"{key} = {_short_number(value)}"


COMPONENTS = ("residual", "progressive", "bounded")


def _variant_label(method: str, variant: str) -> str:
    """A bar's label: the enabled components, or the parameters the variant sets."""
    params = variant_params(variant)
    if params and set(params) <= set(COMPONENTS):
        text = " + ".join(k for k in COMPONENTS if params.get(k) == "1") or "no component"
    else:
        text = ", ".join(f"{k}={v}" for k, v in params.items()) or variant
    return f"{method}: {text}"


def ablation_figures(curves: pd.DataFrame, out: Path) -> list[Path]:
    return [path for name, fig in build_ablations(curves) for path in _save(fig, out, name)]


def build_ablations(curves: pd.DataFrame) -> list[tuple[str, object]]:
    """(name, figure) per ablation. Variants of a method that set the same parameters form a
    family: one numeric parameter gives curves per value (sequential colours, the paper's alpha
    and H figures); the other families share one figure of final-success bars."""
    figures, bars = [], []
    index = curves.index.to_frame(index=False)[["method", "variant"]].drop_duplicates()
    for method, group in index.groupby("method"):
        families: dict[tuple[str, ...], list[str]] = {}
        for variant in group.variant:
            families.setdefault(tuple(sorted(variant_params(variant))), []).append(variant)
        for keys, variants in families.items():
            if len(variants) < 2:
                continue
            numeric = all(number(variant_params(v)[k]) is not None for v in variants for k in keys)
            if numeric and len(keys) == 2:
                figures.append((f"ablation_{keys[0]}_{keys[1]}", build_heatmap(curves, method, variants, keys)))
                continue
            if not numeric or len(keys) != 1:
                bars += [(method, v) for v in variants]
                continue
            values = [number(variant_params(v)[keys[0]]) for v in variants]
            ordered = sorted(zip(values, variants))
            cmap = plt.get_cmap("viridis")
            algos = [(method, v, _value_label(keys[0], x)) for x, v in ordered]
            colors = {label: cmap(0.9 * i / max(1, len(algos) - 1)) for i, (_, _, label) in enumerate(algos)}
            name = f"ablation_{keys[0]}" if index.method.nunique() == 1 else f"ablation_{method}_{keys[0]}"
            figures.append((name, build_curves(curves, algos, colors, title=f"{method}: {keys[0]} ablation")))
    if bars:
        keep = pd.MultiIndex.from_frame(curves.index.to_frame(index=False)[["method", "variant"]]).isin(bars)
        figures.append(("ablation", build_final(curves[keep], by_variant=True)))
    return figures


def build_heatmap(curves: pd.DataFrame, method: str, variants: list[str], keys: tuple[str, str]):
    """Final success over a 2-D grid (x: ``keys[0]``, y: ``keys[1]``), one panel per task, each
    cell annotated with its mean and seed count."""
    tasks = sorted(curves.index.get_level_values("task").unique())
    points = {v: tuple(number(variant_params(v)[k]) for k in keys) for v in variants}
    xs, ys = (sorted({p[i] for p in points.values()}) for i in (0, 1))
    fig, axes = plt.subplots(1, len(tasks), figsize=(0.75 * len(xs) * len(tasks) + 2.5, 0.55 * len(ys) + 1.6),
                             squeeze=False)
    for ax, task in zip(axes.flat, tasks):
        grid = np.full((len(ys), len(xs)), np.nan)
        seeds = np.zeros_like(grid, dtype=int)
        for variant, (x, y) in points.items():
            cell = _cell(curves, task, method, variant)
            if cell is None:
                continue
            grid[ys.index(y), xs.index(x)] = cell.iloc[:, -1].mean()
            seeds[ys.index(y), xs.index(x)] = len(cell)
        image = ax.imshow(grid, vmin=0, vmax=1, cmap="viridis", origin="lower", aspect="auto")
        for (i, j), value in np.ndenumerate(grid):
            if value == value:
                ax.text(j, i, f"{value:.2f}\nn={seeds[i, j]}", ha="center", va="center", fontsize=7,
                        color="k" if value > 0.6 else "w")
        ax.set_xticks(range(len(xs)), [_short_number(x) for x in xs])
        ax.set_yticks(range(len(ys)), [f"{y:g}" for y in ys])
        ax.set_xlabel(keys[0])
        ax.set_title(task, fontsize=11)
    axes.flat[0].set_ylabel(keys[1])
    fig.colorbar(image, ax=list(axes.flat), label="final success rate", shrink=0.9)
    fig.suptitle(f"{method}: final success over {keys[1]} x {keys[0]}", fontsize=12, y=1.02)
    return fig


def final_figure(curves: pd.DataFrame, out: Path) -> list[Path]:
    return _save(build_final(curves), out, "final")


def build_final(curves: pd.DataFrame, by_variant: bool = False):
    tasks = sorted(curves.index.get_level_values("task").unique())
    algos = _algorithms(curves)
    if by_variant:
        algos = [(m, v, _variant_label(m, v)) for m, v, _ in algos]
    colors = _colors([a[2] for a in algos])
    width = 0.8 / len(algos)
    legend_inches = _legend_inches([a[2] for a in algos])
    fig, ax = plt.subplots(figsize=(min(24.0, max(3.0, len(tasks) * (0.22 * len(algos) + 0.5)) + legend_inches), 3.6),
                           layout="constrained")
    rng = np.random.default_rng(0)
    for j, (method, variant, label) in enumerate(algos):
        xs, means, stds, dot_x, dot_y = [], [], [], [], []  # one bar and one scatter call per method
        for i, task in enumerate(tasks):
            cell = _cell(curves, task, method, variant)
            if cell is None:
                continue
            final = cell.iloc[:, -1].to_numpy()
            x = i - 0.4 + width * (j + 0.5)
            xs.append(x)
            means.append(final.mean())
            stds.append(final.std(ddof=1) if len(final) > 1 else 0.0)
            dot_x += list(x + rng.uniform(-width * 0.25, width * 0.25, len(final)))
            dot_y += list(final)
        if xs:
            ax.bar(xs, means, width * 0.9, color=colors[label], alpha=0.8, yerr=stds, capsize=2, label=label)
            ax.scatter(dot_x, dot_y, s=10, color="k", zorder=3)
    ax.set_xticks(range(len(tasks)), tasks, rotation=20, ha="right")
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("final success rate")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), frameon=False)
    return fig


def _intervals_figure(est: dict, names: list[str], colors: dict, title: str):
    from rliable import plot_utils

    fig, _ = plot_utils.plot_interval_estimates(est["point"], est["ci"], metric_names=["IQM", "Mean", "Median",
                                                "Optimality gap"], algorithms=names, colors=colors,
                                                xlabel="final success rate", subfigure_width=3.2,
                                                row_height=0.5, xlabel_y_coordinate=-0.9 / len(names))
    axes = fig.axes  # centred over the panels, not the figure: long labels widen it to the left
    middle = (axes[0].get_position().x0 + axes[-1].get_position().x1) / 2
    fig.suptitle(f"{title}, final success, 95% stratified bootstrap CIs", x=middle, y=1 + 0.8 / len(names),
                 fontsize=11)  # offsets in figure fractions: the figure is 0.5 inch per algorithm tall
    return fig


def _legend_beside(ax, names: list[str], colors: dict) -> None:
    """One line per algorithm, outside the axes on the right (inside, it hid the curves)."""
    ax.legend([Line2D([], [], color=colors[n], lw=2) for n in names], names, loc="upper left",
              bbox_to_anchor=(1.02, 1.0), fontsize=9, frameon=False)


def build_aggregates(curves: pd.DataFrame, cache_dir: Path, reps: int = 2_000,
                     reference_method: str = REFERENCE) -> list[tuple[str, object]]:
    """The rliable figures as (name, figure); every algorithm carries its label and colour from
    the curve figure, in its order (``reference_method`` first), so the figures read alike."""
    from rliable import plot_utils

    final, tasks, _ = aggregate.score_arrays(curves, final_only=True)
    full, _, steps = aggregate.score_arrays(curves, final_only=False)
    algos = _algorithms(curves)
    palette = _colors([label for _, _, label in algos])
    per_method = pd.Series([m for m, _, _ in algos]).value_counts()  # score_arrays' names -> the curves' labels
    label_of = {(m if per_method[m] == 1 else f"{m}/{v}"): label for m, v, label in algos}
    rank = {label: i for i, (_, _, label) in enumerate(algos)}
    order = sorted(final, key=lambda n: (n.split("/")[0] != reference_method, rank[label_of[n]]))
    reference = next((n for n in order if n.split("/")[0] == reference_method), None)
    final = {n: final[n] for n in order}  # bootstrapped under score_arrays' names, as `bench table
    full = {n: full[n] for n in order}  # --intervals` does (each name seeds its draws): the same CIs

    def labelled(estimates: dict) -> dict:
        """The estimates keyed by the curves' labels ("a,b" pairs label both)."""
        def label(key: str) -> str:
            return ",".join(label_of[n] for n in key.split(","))
        return {part: {label(k): v for k, v in values.items()} if isinstance(values, dict) else values
                for part, values in estimates.items()}

    names = [label_of[n] for n in order]
    colors = {n: palette[n] for n in names}
    est = labelled(aggregate.interval_estimates(final, reps=reps, cache_dir=cache_dir))
    figures = [("aggregate", _intervals_figure(est, names, colors, _tasks(len(tasks))))]
    suites = sorted({t.split("/")[0] for t in tasks})
    for suite in suites if len(suites) > 1 else []:  # per benchmark suite too, as the paper reports
        columns = [i for i, t in enumerate(tasks) if t.startswith(suite + "/")]
        per_suite = {n: scores[:, columns] for n, scores in final.items()}
        est = labelled(aggregate.interval_estimates(per_suite, reps=reps, cache_dir=cache_dir))
        figures.append((f"aggregate_{suite}", _intervals_figure(est, names, colors,
                                                                f"{suite}, {_tasks(len(columns))}")))

    curve = labelled(aggregate.iqm_curve(full, reps=reps, cache_dir=cache_dir))
    fig, ax = plt.subplots(figsize=(5, 3.5))
    plot_utils.plot_sample_efficiency_curve(np.asarray(steps, dtype=float), curve["point"], curve["ci"],
                                            algorithms=names, colors=colors, xlabel="env steps",
                                            ylabel="IQM success rate", ax=ax, labelsize="large",
                                            ticklabelsize="medium")
    ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: _short_number(x)))  # 100000 ran into 75000
    _legend_beside(ax, names, colors)
    figures.append(("iqm_curve", fig))

    prof = labelled(aggregate.performance_profile(final, reps=reps, cache_dir=cache_dir))
    fig, ax = plt.subplots(figsize=(5, 3.5))
    plot_utils.plot_performance_profiles(prof["profiles"], prof["taus"], performance_profile_cis=prof["ci"],
                                         colors=colors, xlabel=r"final success rate $\tau$", ax=ax,
                                         labelsize="large", ticklabelsize="medium")
    _legend_beside(ax, names, colors)
    figures.append(("profile", fig))

    if reference is not None and len(names) > 1:
        poi = labelled(aggregate.probability_of_improvement(final, reference, reps=reps, cache_dir=cache_dir))
        pairs = list(poi["point"])
        ax = plot_utils.plot_probability_of_improvement(poi["point"], poi["ci"], pair_separator=",",
                                                        colors=[colors[pair.split(",")[1]] for pair in pairs],
                                                        figsize=(4.5, 0.6 + 0.5 * len(pairs)))
        ax.set_xlim(0.0, 1.0)  # the whole probability range, with 0.5 (no improvement) in the middle
        ax.axvline(0.5, ls="--", color="0.5", lw=1)
        # the numbers beside each baseline's name: an interval at 1.00 [1.00, 1.00] draws no bar
        twin = next(other for other in ax.figure.axes if other is not ax)
        labels = []
        for label, pair in zip(twin.get_yticklabels(), pairs):
            low, high = np.ravel(poi["ci"][pair])
            labels.append(f"{label.get_text()}  {poi['point'][pair]:.2f} [{low:.2f}, {high:.2f}]")
        twin.set_yticklabels(labels)
        figures.append(("improvement", ax.figure))
    return figures


def aggregate_figures(curves: pd.DataFrame, out: Path, cache_dir: Path, reps: int = 2_000,
                      reference_method: str = REFERENCE) -> list[Path]:
    return [path for name, fig in build_aggregates(curves, cache_dir, reps, reference_method)
            for path in _save(fig, out, name)]


def make_figures(table: pd.DataFrame, out: Path, cache_dir: Path, metric: str = "success_once",
                 reps: int = 2_000, warn=print, reference: str = REFERENCE) -> list[Path]:
    """Every figure the results hold; ``reference``: the method whose probability of improving
    on each other method is drawn."""
    from bench.results import align

    curves = align(table, metric, warn=warn)
    paths = curves_figure(curves, out) + final_figure(curves, out)
    paths += ablation_figures(curves, out)
    tasks = curves.index.get_level_values("task").nunique()
    seeds = curves.groupby(level=["task", "method", "variant"]).size().min()
    if seeds >= 2 and tasks >= 1:
        paths += aggregate_figures(curves, out, cache_dir, reps=reps, reference_method=reference)
    else:
        warn("note: rliable aggregates need >= 2 seeds per cell; skipped", file=__import__("sys").stderr)
    return paths

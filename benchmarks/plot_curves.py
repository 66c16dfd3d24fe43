"""Success curves of a few `bench train` runs: mean +- std over seeds per method, the base's
step-0 success dashed. (A stopgap for looking at single experiments; `bench plot` is the
harness's real plotting path.)

    python benchmarks/plot_curves.py /tmp/door/policy_decorator /tmp/door/residual_rl --out door.png

Each argument is a folder whose ``seed=*`` subfolders are run directories of one method.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pandas as pd  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("methods", nargs="+", type=Path)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--title", default=None)
    args = parser.parse_args()
    fig, ax = plt.subplots(figsize=(6, 4))
    base_levels = []
    for folder in args.methods:
        runs = [pd.read_csv(d / "eval.csv") for d in sorted(folder.glob("seed=*")) if (d / "eval.csv").exists()]
        if not runs:
            continue
        steps = sorted(set.intersection(*(set(r["env_step"]) for r in runs)))
        table = pd.DataFrame({i: r.set_index("env_step").loc[steps, "success_once"] for i, r in enumerate(runs)})
        mean, std = table.mean(1), table.std(1, ddof=0)
        line, = ax.plot(steps, mean, label=f"{folder.name} (n={len(runs)})")
        ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.2)
        base_levels.append(table.iloc[0].mean())
    if base_levels:
        ax.axhline(sum(base_levels) / len(base_levels), ls="--", color="gray", label="base (step 0)")
    ax.set_xlabel("env steps")
    ax.set_ylabel("success rate (eval, fixed seeds)")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(args.title or ", ".join(f.name for f in args.methods))
    ax.legend()
    fig.tight_layout()
    fig.savefig(args.out, dpi=120)
    print(args.out)


if __name__ == "__main__":
    main()

"""Each run's evaluations in one line: the per-seed view a study README shows beside its tables.

    python scripts/study_seeds.py results/door_screen [--column residual_abs] [--method policy_decorator] [--last 3]

One line per run under the folder that has evaluated (done or not): ``method (variant) seed=N: 0k 0.52, 25k 0.00, ...``
with ``success_once`` at every evaluation, or the column named (a diagnostic column of eval.csv,
such as the residual's mean size); with ``--last K``, each run's mean of its last K evaluations
instead (the protocol's metric, per seed).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from bench.results import scan_runs


def _step_label(step: int) -> str:
    return f"{step // 1000}k" if step % 1000 == 0 else f"{step:,}"


def seed_lines(study: Path, column: str = "success_once", method: str | None = None,
               last: int | None = None) -> list[str]:
    lines = []
    runs = sorted(scan_runs(study), key=lambda r: (r[0]["method"], r[0]["variant"], r[0]["seed"]))
    for run, evals in runs:
        if (method and run["method"] != method) or not evals:  # runs not started have nothing to show
            continue
        status = "" if run["status"] == "done" else f" ({run['status']})"
        scores = [float(row.get(column) or "nan") for row in evals]
        if last is not None:
            tail = scores[-last:]
            values = [f"mean of the last {len(tail)} {sum(tail) / len(tail):.2f}"]
        else:
            values = [f"{_step_label(int(row['env_step']))} " + ("-" if math.isnan(v) else f"{v:.2f}")
                      for row, v in zip(evals, scores)]
        lines.append(f"{run['method']} ({run['variant']}) seed={run['seed']}{status}: {', '.join(values)}")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("study", type=Path)
    parser.add_argument("--column", default="success_once", help="an eval.csv column (default success_once)")
    parser.add_argument("--method", help="only this method's runs")
    parser.add_argument("--last", type=int, help="each run's mean of its last K evaluations instead")
    args = parser.parse_args()
    if args.last is not None and args.last < 1:
        parser.error(f"--last must be >= 1, got {args.last}")
    print("\n".join(seed_lines(args.study, args.column, args.method, args.last)))


if __name__ == "__main__":
    main()

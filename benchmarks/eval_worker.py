"""A run with its evaluations in the training process and with them in a forked worker
(``engine.eval_worker``), one after the other on the same machine: wall time, evaluation's share,
and the evaluation rows, which must be the same.

    python benchmarks/eval_worker.py                      # Pen, the comparison study's base and settings
    python benchmarks/eval_worker.py --task maniskill/StackCube --base bet --base-ckpt CKPT --steps 4000 \
        --set method.alpha=0.03                           # the StackCube study's settings

Give it two free cores (the worker needs one beside the run's): on a machine busy with other runs
the figures mean nothing.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from hardware import cpu_isa

ROOT = Path(__file__).resolve().parents[1]
STUDY = ["sac.learning_starts=2000", "sac.critic_layer_norm=True", "sac.actor_lr=3e-4", "sac.critic_lr=3e-4",
         "method.alpha=0.3", "method.H=20000", "engine.threads=1"]


def run(out: Path, args, worker: bool) -> tuple[float, dict, list[dict]]:
    sets = [*STUDY, f"engine.eval_every={args.eval_every}", *args.set, f"engine.eval_worker={worker}"]
    command = [sys.executable, "-m", "bench.cli", "train", args.task, "--method", args.method, "--base", args.base,
               "--base-ckpt", str(args.base_ckpt), "--steps", str(args.steps), "--out", str(out), "--json",
               *[x for s in sets for x in ("--set", s)]]
    start = time.perf_counter()
    summary = json.loads(subprocess.run(command, cwd=ROOT, check=True, capture_output=True, text=True).stdout)
    wall = time.perf_counter() - start
    with open(out / "eval.csv") as f:
        evals = [{k: v for k, v in row.items() if k != "wall_time"} for row in csv.DictReader(f)]
    return wall, summary, evals


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="adroit/Pen")
    parser.add_argument("--method", default="policy_decorator")
    parser.add_argument("--base", default="mlp")
    parser.add_argument("--base-ckpt", type=Path, default=ROOT / "results/pen_comparison/bases/plain_mlp_step750.pt")
    parser.add_argument("--steps", type=int, default=10000)
    parser.add_argument("--eval-every", type=int, default=2000)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="after the defaults")
    args = parser.parse_args()
    machine = cpu_isa()
    print(f"{args.task}, {args.method}, {args.steps} env steps, an evaluation every {args.eval_every}; "
          f"CPU: {machine['cpu']} ({', '.join(machine['isa'])}), {len(os.sched_getaffinity(0))} cores")
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for worker in (False, True):
            wall, summary, evals = run(Path(tmp) / f"worker={worker}", args, worker)
            results[worker] = evals
            seconds = summary["seconds"]
            print(f"eval_worker={worker!s:5}: {wall:6.1f} s end to end, evaluations {seconds['eval']:6.1f} s "
                  f"({seconds['eval'] / summary['wall_time']:.2f} of the run's wall time "
                  f"{summary['wall_time']:.1f} s), training {summary['env_steps_per_s']:.0f} env-steps/s")
    same = results[False] == results[True]
    print(f"evaluation rows identical: {same}")
    if not same:
        for here, forked in zip(results[False], results[True]):
            if here != forked:
                print(f"  step {here['env_step']}: " + ", ".join(
                    f"{k} {here[k]} vs {forked.get(k)}" for k in here if here[k] != forked.get(k)))
        sys.exit(1)


if __name__ == "__main__":
    main()

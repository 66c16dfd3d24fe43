"""Write a synthetic sweep directory (known curves, no training) for testing and timing the
aggregation: ``bench plot`` / ``bench table`` on 10 seeds x 8 tasks x 9 methods.

    python benchmarks/synthetic_results.py /tmp/synthetic --seeds 10 --tasks 8 --methods 9
    time bench plot /tmp/synthetic
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

METHODS = ["policy_decorator", "residual_rl", "jsrl", "base", "sac", "fish", "rlpd", "rot", "calql"]
TASKS = ["maniskill/StackCube", "maniskill/PegInsertionSide", "maniskill/TurnFaucet", "maniskill/PushChair",
         "adroit/Door", "adroit/Pen", "adroit/Hammer", "adroit/Relocate"]


def write_run(run_dir: Path, task: str, method: str, seed: int, curve: np.ndarray, steps: np.ndarray,
              status: str = "done") -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    lines = ["env_step,env_steps_actual,wall_time,policy,success_once,success_at_end,return,length,episodes"]
    for i, (step, value) in enumerate(zip(steps, curve)):
        lines.append(f"{step},{step},{i},{'base' if i == 0 else 'learned'},{value},{value * 0.9},{value},100,50")
    (run_dir / "eval.csv").write_text("\n".join(lines) + "\n")
    (run_dir / "run.json").write_text(json.dumps({"task": task, "method": method, "seed": seed, "status": status,
                                                  "error": None if status != "failed" else "synthetic failure"}))
    every = int(steps[1] - steps[0]) if len(steps) > 1 else max(int(steps[-1]), 1)
    (run_dir / "config.json").write_text(json.dumps({"config": {"engine": {"total_steps": int(steps[-1]),
                                                                           "eval_every": every}}}))
    if status == "done":
        (run_dir / "DONE").write_text("synthetic\n")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("out", type=Path)
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--tasks", type=int, default=8)
    parser.add_argument("--methods", type=int, default=9)
    parser.add_argument("--evals", type=int, default=21)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    steps = np.linspace(0, 1_000_000, args.evals).astype(int)
    for t, task in enumerate(TASKS[:args.tasks]):
        base = 0.2 + 0.6 * rng.random()
        for m, method in enumerate(METHODS[:args.methods]):
            gain = (1 - base) * (0.9 - 0.1 * m) if method != "base" else 0.0
            for seed in range(args.seeds):
                rate = 3 + rng.random() * 3
                curve = base + gain * (1 - np.exp(-rate * steps / steps[-1])) + rng.normal(0, 0.03, len(steps))
                curve[0] = base
                write_run(args.out / task / method / "bet" / f"seed={seed}", task, method, seed,
                          np.clip(curve, 0, 1).round(3), steps)
    print(args.out)


if __name__ == "__main__":
    main()

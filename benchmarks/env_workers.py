"""Env stepping with the simulators in this process and in W worker processes (``engine.env_workers``),
random actions, auto-resets included, one process after another on the same machine.

    python benchmarks/env_workers.py --task maniskill/StackCube --envs 4 --workers 0,1,2,4
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from hardware import cpu_isa

from tasks.envs import make_vec_env


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--task", default="maniskill/StackCube")
    parser.add_argument("--envs", type=int, default=4)
    parser.add_argument("--workers", default="0,2")
    parser.add_argument("--steps", type=int, default=200, help="steps of all envs, timed")
    args = parser.parse_args()
    machine = cpu_isa()
    print(f"{args.task}, {args.envs} envs; CPU: {machine['cpu']} ({', '.join(machine['isa'])}), "
          f"{len(__import__('os').sched_getaffinity(0))} cores")
    rng = np.random.default_rng(0)
    for workers in (int(w) for w in args.workers.split(",")):
        with make_vec_env(args.task, args.envs, seed=0, workers=workers) as env:
            env.reset()
            for _ in range(5):
                env.step(rng.uniform(-1, 1, (args.envs, env.act_dim)))
            start = time.perf_counter()
            for _ in range(args.steps):
                env.step(rng.uniform(-1, 1, (args.envs, env.act_dim)))
            rate = args.envs * args.steps / (time.perf_counter() - start)
        print(f"workers {workers}: {rate:7.1f} env-steps/s")


if __name__ == "__main__":
    main()

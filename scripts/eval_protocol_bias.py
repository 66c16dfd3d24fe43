"""How much "the first N episodes to finish" over-states a base's success, measured on real episodes.

The official Policy Decorator code evaluates by running E envs and counting the first N episodes
that finish (offline selection: 100 over 10 envs; online: 50 over 5). With termination on
success, successful episodes are shorter, so they finish first and are over-counted. bench's
evaluation runs exactly N fixed seeds instead (``methods/evaluation.py``). This script runs a
stored base on fresh fixed-seed episodes in its rollout mode, keeps each episode's success and
length, and replays the official protocol on them: each env runs episodes drawn from the measured
ones back to back, and the estimate is the success among the first N finished (with every episode
that finishes at the step the N-th does). Many draws give the protocol's mean and spread.

    python scripts/eval_protocol_bias.py --task adroit/Door --ckpt results/bases/door/bet.pt \
        --episodes 200 --out results/bases/door/eval_protocol.json
    python scripts/eval_protocol_bias.py --render results/bases/door/eval_protocol.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

import numpy as np  # noqa: E402

PROTOCOLS = ((10, 100), (5, 50))  # (envs, first N finished): the official offline and online evaluations
FRESH_SEED = 1  # the seed of training's final evaluation and of the robustness script's fresh episodes


def first_finished_success(queues: list[list[tuple[bool, int]]], count: int) -> float:
    """Success among the first ``count`` episodes to finish, each env running its queue of
    (success, length) episodes back to back from step 0; every episode that ends at the step the
    ``count``-th one does is counted too (the official loop checks the count after a whole step)."""
    finishes = []
    for queue in queues:
        ends = np.cumsum([length for _, length in queue])
        finishes += [(int(t), bool(s)) for t, (s, _) in zip(ends, queue)]
    if len(finishes) < count:
        raise ValueError(f"the queues hold {len(finishes)} episodes, fewer than {count}")
    finishes.sort(key=lambda f: f[0])
    last = finishes[count - 1][0]
    counted = [s for t, s in finishes if t <= last]
    return float(np.mean(counted))


def protocol_estimates(success: np.ndarray, length: np.ndarray, envs: int, count: int, draws: int,
                       seed: int = 0) -> np.ndarray:
    """``draws`` estimates by the first-finished protocol, each env's episodes drawn with
    replacement from the measured ones (``count`` per env: enough for any order of finishing)."""
    rng = np.random.default_rng(seed)
    out = np.empty(draws)
    for d in range(draws):
        picks = rng.integers(len(success), size=(envs, count))
        out[d] = first_finished_success([[(success[i], length[i]) for i in row] for row in picks], count)
    return out


def measure(task: str, checkpoint: str, episodes: int, threads: int) -> dict:
    import torch

    from bench.training import cpu_model
    from methods.base.frozen import FrozenPolicy, load_model, resolve_rollout_mode
    from methods.base.vision import acting_parts
    from methods.evaluation import evaluate
    from tasks.envs import make_vec_env
    from tasks.registry import get_task

    torch.set_num_threads(threads)
    spec = get_task(task)
    model, stats, payload = load_model(checkpoint, spec.id)
    model, stats, _ = acting_parts(model, stats)
    mode = resolve_rollout_mode(model, payload, None)
    env = make_vec_env(spec, 10, FRESH_SEED)
    start = time.perf_counter()
    try:
        policy = FrozenPolicy(model, stats, env.num_envs, seed=FRESH_SEED, task_id=spec.id, rollout_mode=mode)
        result = evaluate(env, policy.act, policy.reset, episodes, FRESH_SEED)
    finally:
        env.close()
    return {"task": task, "checkpoint": str(checkpoint), "rollout_mode": mode, "seed": FRESH_SEED,
            "horizon": spec.horizon, "success": [e.success_once for e in result.episodes],
            "length": [e.length for e in result.episodes], "seconds": round(time.perf_counter() - start, 1),
            "cpu": cpu_model(), "threads": threads}


def render(record: dict, draws: int = 10_000) -> str:
    success, length = np.asarray(record["success"], bool), np.asarray(record["length"], int)
    n = len(success)
    lines = [f"{record['task']}, `{Path(record['checkpoint']).name}` ({record['rollout_mode']} mode), {n} fresh "
             f"fixed-seed episodes (seed {record['seed']}): success {success.mean():.0%}; mean length "
             f"{length[success].mean():.0f} steps when it succeeds, {length[~success].mean():.0f} when it fails "
             f"(horizon {record['horizon']})", "",
             "| protocol | success (mean of draws) | 5-95% of draws |", "|---|---|---|",
             f"| exactly {n} fixed seeds (bench) | {success.mean():.0%} | - |"]
    for envs, count in PROTOCOLS:
        est = protocol_estimates(success, length, envs, count, draws)
        lo, hi = np.percentile(est, [5, 95])
        lines.append(f"| first {count} finished over {envs} envs (official) | {est.mean():.0%} | {lo:.0%}-{hi:.0%} |")
    return "\n".join(lines) + f"\n\n{draws:,} draws; each env's episodes drawn with replacement from the measured ones.\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task")
    parser.add_argument("--ckpt")
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, help="where the per-episode record goes (JSON)")
    parser.add_argument("--render", type=Path, help="a record this script wrote: print its table only")
    args = parser.parse_args(argv)
    if args.render is not None:
        print(render(json.loads(args.render.read_text())), end="")
        return 0
    if not (args.task and args.ckpt and args.out):
        parser.error("give --task, --ckpt and --out (or --render RECORD)")
    from bench.rundir import write_json

    record = measure(args.task, args.ckpt, args.episodes, args.threads)
    write_json(args.out, record)
    print(render(record), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())

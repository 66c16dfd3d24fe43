"""How fragile is a base policy? Its success under action noise and constant action offsets.

Every condition runs the project's evaluation protocol (the same fixed seeds, exactly E
episodes) on fresh simulators with a fresh ``FrozenPolicy`` of the same seed, so conditions
differ only in what is added to the base's actions: N(0, sigma) noise or a constant +-size on
every action dim, in the env's action units, clipped to the env's action bounds.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Sequence

import torch

from methods.base.frozen import FrozenPolicy, load_model, resolve_rollout_mode
from methods.base.vision import acting_parts
from methods.evaluation import evaluate
from tasks.envs import make_vec_env
from tasks.errors import BenchError
from tasks.registry import get_task

NOISE = (0.0, 0.01, 0.02, 0.05, 0.1)
OFFSETS = (0.01, 0.02, 0.05)


def parse_sizes(text: str) -> tuple[float, ...]:
    """``"0.01,0.05"`` -> (0.01, 0.05), for the command line."""
    try:
        sizes = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise BenchError(f"expected comma-separated numbers, got {text!r}") from None
    return sizes


def probe_base(task: str, arch: str | None, checkpoint: str | os.PathLike,
               noise: Sequence[float] = NOISE, offsets: Sequence[float] = OFFSETS,
               episodes: int = 50, seed: int = 0, rollout_mode: str | None = None,
               num_envs: int = 10, progress: bool = False) -> list[dict]:
    """Success of a stored base policy, clean and under each perturbation.

    Args:
        task: registry id.
        arch: the checkpoint's architecture (checked; None accepts any).
        checkpoint: a base checkpoint, as ``bench train-base`` writes.
        noise: sigmas of N(0, sigma) noise on every action dim (0 is the clean row, always run).
        offsets: sizes of a constant offset on every action dim; +size and -size get a row each.
        episodes: episodes per condition (the same fixed seeds for all).
        seed: picks the evaluation seeds; also seeds the base's sampling and the noise.
        rollout_mode: ``eval`` or ``dropout``; None = the checkpoint's preferred mode.
        num_envs: parallel envs.
        progress: one line per condition on stderr.

    Returns:
        One row per condition: perturbation (``none``, ``noise`` or ``offset``), size (signed
        for offsets), success, success_at_end, return, length, episodes, rollout_mode, seconds.
    """
    if episodes < 1 or num_envs < 1:
        raise BenchError("episodes and num_envs must be >= 1")
    if any(s < 0 for s in (*noise, *offsets)):
        raise BenchError("noise and offset sizes must be >= 0")
    spec = get_task(task)
    model, stats, payload = load_model(checkpoint, spec.id)
    if arch is not None and payload["arch"] != arch:
        raise BenchError(f"base checkpoint {checkpoint} is a {payload['arch']}, not {arch}")
    if (model.obs_dim, model.act_dim) != (spec.obs_dim, spec.act_dim):
        raise BenchError(f"base checkpoint {checkpoint} has dims {(model.obs_dim, model.act_dim)}, "
                         f"the task {(spec.obs_dim, spec.act_dim)}")
    model, stats, encoder = acting_parts(model, stats)  # an image base acts on its camera
    mode = resolve_rollout_mode(model, payload, rollout_mode)
    conditions = [("none", 0.0)] + [("noise", float(s)) for s in noise if s > 0]
    conditions += [("offset", sign * float(s)) for s in offsets if s > 0 for sign in (1, -1)]
    env = make_vec_env(spec, num_envs, seed, obs_mode="state" if encoder is None else "rgb", encoder=encoder)
    space = env.envs[0].action_space
    low, high = torch.as_tensor(space.low).float(), torch.as_tensor(space.high).float()
    rows = []
    try:
        for i, (kind, size) in enumerate(conditions):
            if i:
                env.renew()  # a reused simulator drifts from a fresh one (ManiSkill)
            policy = FrozenPolicy(model, stats, env.num_envs, seed=seed, task_id=spec.id, rollout_mode=mode)
            act = _perturbed(policy, kind, size, low, high, torch.Generator().manual_seed(seed))
            start = time.perf_counter()
            m = evaluate(env, act, policy.reset, episodes, seed).metrics()
            rows.append({"perturbation": kind, "size": size, "success": m["success_once"],
                         "success_at_end": m["success_at_end"], "return": m["return"], "length": m["length"],
                         "episodes": int(m["episodes"]), "rollout_mode": mode,
                         "seconds": round(time.perf_counter() - start, 1)})
            if progress:
                label = "clean" if kind == "none" else f"{kind} {_size(kind, size)}"
                print(f"probe {spec.id} ({mode}): {label}: success {m['success_once']:.0%} "
                      f"({rows[-1]['seconds']} s)", file=sys.stderr, flush=True)
    finally:
        env.close()
    return rows


def _perturbed(policy: FrozenPolicy, kind: str, size: float, low: torch.Tensor, high: torch.Tensor,
               generator: torch.Generator):
    def act(obs: torch.Tensor) -> torch.Tensor:
        action = policy.act(obs)
        if kind == "none":  # untouched, so the clean row is exactly a plain evaluation
            return action
        if kind == "noise":
            action = action + size * torch.randn(action.shape, generator=generator)
        else:
            action = action + size
        return action.clamp(low, high)
    return act


def _size(kind: str, size: float) -> str:
    return "-" if kind == "none" else f"{size:+g}" if kind == "offset" else f"{size:g}"


def render_probe(rows: list[dict]) -> str:
    """The rows as a markdown table, with each condition's change against the clean row."""
    clean = next((r["success"] for r in rows if r["perturbation"] == "none"), None)
    lines = ["| perturbation | size | success | vs clean | return | length | episodes |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        delta = "-" if clean is None or r["perturbation"] == "none" else f"{100 * (r['success'] - clean):+.0f} pp"
        lines.append(f"| {r['perturbation']} | {_size(r['perturbation'], r['size'])} | {r['success']:.0%} "
                     f"| {delta} | {r['return']:.2f} | {r['length']:.1f} | {r['episodes']} |")
    return "\n".join(lines) + "\n"

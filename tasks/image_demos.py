"""State demonstrations re-rendered as image demonstrations (``obs_mode=rgb``).

A demo that started from a seeded reset of the task's env is replayed there: its seed is the one
it records (ManiSkill's generated demos), or found by matching its first observation against the
resets of a seed range (the Adroit expert demos in shared/ were rolled out from seeds 10000 on),
and its actions are stepped open-loop in the env's image mode. ManiSkill's CPU simulation
replays exactly (drift 0, tested on StackCube). MuJoCo
is deterministic, but the recorded actions are float32 roundings of the expert's, so a replay
drifts (Pen: 0.007 by step 92 of 200); the image demo therefore keeps the replayed states beside
their frames (consistent with each other, and with what the env does with these actions), its
per-step success, and the largest drift from the record. A replay that drifts past
``DRIFT_LIMIT`` is not the recorded demo (human demos recorded on another env version, say):
an error that names the episode and step, never silently other frames; with ``drop_diverging``
such demos are left out instead, and listed in the file's meta (``dropped``). Of the 25 Pen
expert demos in shared/, 24 replay within 0.05 (10 of them exactly); one (seed 10010) leaves its
record at step 24, where the pen's contact amplifies the rounding. The result is cached under
the data dir, keyed by a fingerprint of the source's observations and actions, the render
settings and the simulator's version, as uint8 in a compressed ``.npz`` (written to a temporary
file and renamed). ``bench demos TASK --from FILE --obs-mode rgb`` is the command.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from tasks.dataset import DemoDataset, Episode
from tasks.errors import BenchError
from tasks.registry import TaskSpec, get_task, suite_module

START_TOLERANCE = 1e-5  # a reset matches a demo's first observation (float32 records)
DRIFT_LIMIT = 0.05  # max |replayed - recorded| per observation entry along a replay


def reset_table(spec: TaskSpec, seeds: list[int]) -> np.ndarray:
    """(len(seeds), obs_dim): each seed's first observation (a state env: no rendering)."""
    from tasks.envs import make_env

    env = make_env(spec, terminate_on_success=False)
    try:
        return np.stack([env.reset(seed=int(seed))[0] for seed in seeds])
    finally:
        env.close()


def find_seed(table: np.ndarray, seeds: list[int], first_obs: np.ndarray) -> int | None:
    """The first seed whose reset gives ``first_obs`` (None if none does)."""
    hits = np.flatnonzero(np.abs(table - first_obs).max(1) <= START_TOLERANCE)
    return int(seeds[hits[0]]) if len(hits) else None


def replay(env, episode: Episode, seed: int, label: str) -> dict[str, np.ndarray]:
    """The episode's actions replayed from ``seed``: per step its frame (T, H, W, 3) uint8, state
    and success, and ``drift``, the largest distance from the recorded observations."""
    obs, _ = env.reset(seed=seed)
    frames, states, success, drift = [obs["rgb"]], [obs["state"]], [], 0.0
    for t, action in enumerate(episode.actions):
        obs, _, _, _, info = env.step(action)
        success.append(info["success"])
        if t + 1 == len(episode):
            break
        gap = float(np.abs(obs["state"] - episode.observations[t + 1]).max())
        if gap > DRIFT_LIMIT:
            raise BenchError(f"{label}: the replay leaves the recorded observations at step {t + 1} "
                             f"(max difference {gap:.3g} > {DRIFT_LIMIT}); this demo cannot be re-rendered")
        drift = max(drift, gap)
        frames.append(obs["rgb"])
        states.append(obs["state"])
    return {"images": np.stack(frames), "observations": np.stack(states), "success": np.array(success),
            "drift": np.float32(drift)}


def fingerprint(spec: TaskSpec, dataset: DemoDataset) -> str:
    settings = suite_module(spec.suite).render_settings()
    digest = hashlib.sha256(json.dumps({"task": spec.id, **settings}, sort_keys=True).encode())
    for episode in dataset.episodes:
        digest.update(np.ascontiguousarray(episode.observations).tobytes())
        digest.update(np.ascontiguousarray(episode.actions).tobytes())
    return digest.hexdigest()[:12]


def image_demos(task: str | TaskSpec, dataset: DemoDataset, seeds: Iterable[int], cache: Path,
                drop_diverging: bool = False) -> Path:
    """The image version of ``dataset`` (cached at ``cache/<task>/<fingerprint>.npz``); keys as
    the state files' plus ``images`` (N, H, W, 3) uint8, ``seeds`` and ``drift``."""
    from tasks.envs import make_env

    spec = get_task(task) if isinstance(task, str) else task
    path = Path(cache) / spec.id / f"{fingerprint(spec, dataset)}{'-kept' if drop_diverging else ''}.npz"
    if path.is_file():
        return path
    seeds = [int(s) for s in seeds]
    unseeded = any(e.seed is None for e in dataset.episodes)
    table = reset_table(spec, seeds) if unseeded and seeds else None
    env = make_env(spec, terminate_on_success=False, obs_mode="rgb")
    try:
        replays, found, episodes, dropped = [], [], [], []
        for k, episode in enumerate(dataset.episodes):
            seed = episode.seed
            if seed is None:
                seed = find_seed(table, seeds, episode.observations[0]) if table is not None else None
            if seed is None:
                span = f"seeds {seeds[0]}..{seeds[-1]}" if seeds else "no seeds"
                raise BenchError(f"demo {k}: no reset among {span} gives its first observation; it was not "
                                 "recorded from a seeded reset of this env (or choose the seeds: --replay-seeds A:B)")
            try:
                replays.append(replay(env, episode, seed, f"demo {k} (seed {seed})"))
            except BenchError as error:
                if not drop_diverging:
                    raise
                dropped.append({"demo": k, "seed": seed, "why": str(error)})
                continue
            found.append(seed)
            episodes.append(episode)
    finally:
        env.close()
    if not replays:
        raise BenchError(f"none of the {len(dataset.episodes)} demos replays: {dropped[0]['why']}")
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.stem}.{os.getpid()}.tmp.npz")
    drift = [float(r["drift"]) for r in replays]
    np.savez_compressed(
        temporary, **{key: np.concatenate([r[key] for r in replays]) for key in ("images", "observations", "success")},
        actions=np.concatenate([e.actions for e in episodes]),
        rewards=np.concatenate([r["success"] for r in replays]).astype(np.float32),
        episode_lengths=np.array([len(e) for e in episodes]), seeds=np.array(found), drift=np.array(drift),
        meta=json.dumps({**dataset.meta, "obs_mode": "rgb", "rendered_from": dataset.meta.get("source"),
                         "dropped": dropped, "max_drift": max(drift), "replayed_success": float(np.mean([r["success"].any() for r in replays]))}))
    os.replace(temporary, path)
    return path


def load_images(path: Path) -> DemoDataset:
    """An image demo file as a dataset whose episodes carry their frames (``Episode.images``)."""
    dataset = DemoDataset.load(path)
    with np.load(path, allow_pickle=False) as data:
        images = data["images"]
    start = 0
    for episode in dataset.episodes:
        episode.images, start = images[start:start + len(episode)], start + len(episode)
    return dataset

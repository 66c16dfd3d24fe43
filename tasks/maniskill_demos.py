"""Generate ManiSkill demonstrations with ManiSkill's own motion-planning solutions.

Each worker process owns two CPU-sim envs: one in ``pd_joint_pos`` that the motion planner
drives, and one in the task's control mode with state observations. For each seed the planner
solves the task; its joint-position actions are then converted closed-loop to the task's
control mode with ManiSkill's converter (the same one ``replay_trajectory`` uses), recording
observations, actions and success. Only episodes that succeed after conversion are kept.

Seeds are tried in increasing order and the first ``num`` successful ones are kept, so the
result depends only on the request, not on how many workers ran it.

A failure that every seed would meet stops the whole pool with one line: the Vulkan driver is
tried in the parent before any worker starts, a worker that cannot build its envs reports why
instead of dying (``multiprocessing.Pool`` would respawn it forever), and a worker that dies
anyway (a crash, the OOM killer) breaks the pool instead of hanging it.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import signal
import sys
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import gymnasium as gym
import numpy as np

from tasks.dataset import DemoDataset, Episode
from tasks.errors import BenchError, EnvironmentProblem
from tasks.registry import TaskSpec

# Generous limit for the generation envs: the planner and the converter take more steps than
# the task's horizon on hard seeds, and are judged by success, not by length.
GENERATION_STEP_LIMIT = 2000
_WORKER: dict = {}


def has_solution(env_id: str) -> bool:
    return env_id in solutions()


def solutions() -> dict[str, Callable]:
    from tasks.maniskill import import_maniskill

    import_maniskill()
    from mani_skill.examples.motionplanning.panda.run import MP_SOLUTIONS

    return MP_SOLUTIONS


class _ActionLog(gym.Wrapper):
    """Records the actions the planner sends, cleared at each reset."""

    def reset(self, **kwargs):
        self.actions = []
        return self.env.reset(**kwargs)

    def step(self, action):
        self.actions.append(np.asarray(action, dtype=np.float32).reshape(-1))
        return self.env.step(action)


class _StateLog(gym.Wrapper):
    """Records flat state observations, actions and success of the converted rollout."""

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.obs, self.actions, self.success = [_flat(obs)], [], []
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.actions.append(_flat(action))
        self.obs.append(_flat(obs))
        self.success.append(bool(np.asarray(_numpy(info["success"])).reshape(-1)[0]))
        return obs, reward, terminated, truncated, info


def _numpy(x):
    return x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)


def _flat(x) -> np.ndarray:
    return _numpy(x).astype(np.float32).reshape(-1)


def _init_worker(env_id: str, control_mode: str) -> None:
    """Build the worker's envs; a failure is kept and raised by every task, never by this
    initializer (whose exceptions kill the worker)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    try:
        _build_worker(env_id, control_mode)
    except BenchError as error:  # already one line (a Vulkan driver that fails here, ...)
        _WORKER["error"] = error
    except Exception as error:
        from tasks.vulkan import explain_vulkan_failure

        first_line = (str(error).strip().splitlines() or [""])[0]
        _WORKER["error"] = explain_vulkan_failure(error) or BenchError(
            f"a demo worker could not build {env_id}: {type(error).__name__}: {first_line}")


def _build_worker(env_id: str, control_mode: str) -> None:
    import torch

    torch.set_num_threads(1)  # one core per worker; the workers are the parallelism
    from tasks.maniskill import render_backend, require_render_device

    require_render_device()
    common = dict(sim_backend="physx_cpu", render_mode=None, render_backend=render_backend(),
                  max_episode_steps=GENERATION_STEP_LIMIT)
    _WORKER["env_id"], _WORKER["control_mode"] = env_id, control_mode
    _WORKER["planner_env"] = _ActionLog(gym.make(env_id, obs_mode="none", control_mode="pd_joint_pos", **common))
    _WORKER["state_env"] = _StateLog(gym.make(env_id, obs_mode="state", control_mode=control_mode, **common))
    _WORKER["solve"] = solutions()[env_id]


def _solve_seed(seed: int) -> tuple[int, Episode | None, str]:
    """Plan and convert one seed. Returns (seed, episode or None, failure reason)."""
    if "error" in _WORKER:
        raise _WORKER["error"]
    from mani_skill.trajectory.utils.actions.conversion import from_pd_joint_pos

    planner_env, state_env = _WORKER["planner_env"], _WORKER["state_env"]
    reason = "no motion plan"
    with open(os.devnull, "w") as devnull, contextlib.redirect_stdout(devnull):  # planner prints
        try:
            result = _WORKER["solve"](planner_env, seed=seed, debug=False, vis=False)
        except Exception as error:  # the planner raises on unreachable grasps
            result, reason = -1, f"planner error: {error}"
    if isinstance(result, int) or result is None:
        return seed, None, reason
    if not bool(np.asarray(_numpy(result[-1]["success"])).reshape(-1)[0]):
        return seed, None, "plan did not succeed"
    actions = np.stack(planner_env.actions)
    planner_env.reset(seed=seed)
    state_env.reset(seed=seed)
    from_pd_joint_pos(_WORKER["control_mode"], actions, planner_env, state_env)
    success = np.array(state_env.success, dtype=bool)
    if not success.any():
        return seed, None, "conversion to the control mode did not succeed"
    obs = np.stack(state_env.obs)
    episode = Episode(observations=obs[:-1], actions=np.stack(state_env.actions),
                      rewards=success.astype(np.float32), success=success,
                      final_observation=obs[-1], seed=seed)
    return seed, episode, ""


def generate(spec: TaskSpec, num: int, seed: int = 0, workers: int | None = None,
             progress: bool = True, file_hint: str = "--from PATH",
             partial: Path | None = None) -> tuple[DemoDataset, dict]:
    """Generate ``num`` successful demos for ``spec``; seeds start at ``seed``.

    Returns the dataset and a report: attempts, failures (with reasons counted), wall time.
    ``file_hint`` is how the command in use takes a demonstration file instead. With
    ``partial``, the work so far is saved there every ``num // 20`` kept demos and a later call
    with the same request continues from it, with the same result as an uninterrupted one
    (every seed before the saved point has been tried); the caller deletes it when done.
    """
    if not has_solution(spec.env_id):
        raise BenchError(f"ManiSkill has no motion-planning solution for {spec.env_id}; "
                         f"pass a demonstration file with {file_hint}")
    from tasks.maniskill import require_render_device

    require_render_device()  # in the parent: a driver problem is one line, not one per worker
    workers = max(1, min(workers or os.cpu_count() or 1, num))
    start = time.time()
    kept, failures, next_seed, earlier = _resume(partial, spec, seed)
    resumed = len(kept)
    save_every, saved = max(1, num // 20), len(kept)

    def elapsed() -> float:
        return round(earlier + time.time() - start, 2)

    with _progress_bar(num, spec.id, progress) as bar, \
            _worker_pool(workers, spec.env_id, spec.control_mode) as pool:
        bar.update(min(resumed, num))
        while len(kept) < num:
            # Ask for what is still missing plus a margin for failures, in seed order.
            need = num - len(kept)
            batch = list(range(next_seed, next_seed + max(need + need // 4, workers)))
            next_seed = batch[-1] + 1
            for s, episode, reason in pool.map(_solve_seed, batch):
                if len(kept) >= num:
                    break
                if episode is None:
                    failures[s] = reason
                else:
                    kept[s] = episode
                    bar.update(1)
                    if progress and bar.disable and len(kept) % max(1, num // 10) == 0:
                        # plain lines instead of a bar when stderr is a log file
                        print(f"demos {spec.id}: {len(kept)}/{num} kept, {len(failures)} failed, "
                              f"{elapsed():.0f} s", file=sys.stderr, flush=True)
                    if partial is not None and len(kept) - saved >= save_every and len(kept) < num:
                        _save_partial(partial, spec, seed, kept, failures, s + 1, elapsed())
                        saved = len(kept)
                bar.set_postfix(failed=len(failures))
    episodes = [kept[s] for s in sorted(kept)][:num]
    attempts = len(episodes) + len(failures)
    report = {"attempts": attempts, "failed": len(failures), "failure_reasons": _reasons(failures),
              "seconds": elapsed(), "workers": workers}
    if resumed:
        report["resumed_from"] = resumed
    return DemoDataset(episodes, _meta(spec, seed, report)), report


def _meta(spec: TaskSpec, seed: int, report: dict) -> dict:
    return {"task": spec.id, "env_id": spec.env_id, "control_mode": spec.control_mode,
            "source": "maniskill_motion_planning", "first_seed": seed, **report}


def _reasons(failures: dict[int, str]) -> dict[str, int]:
    reasons: dict[str, int] = {}
    for r in failures.values():
        key = r.split(":")[0]
        reasons[key] = reasons.get(key, 0) + 1
    return reasons


def _save_partial(path: Path, spec: TaskSpec, seed: int, kept: dict[int, Episode],
                  failures: dict[int, str], next_seed: int, seconds: float) -> None:
    """The kept demos, the failed seeds and the first untried seed (written atomically)."""
    meta = _meta(spec, seed, {"seconds": seconds})
    meta.update(partial=True, next_seed=next_seed, failures={str(k): v for k, v in failures.items()})
    DemoDataset([kept[s] for s in sorted(kept)], meta).save(path)


def _resume(path: Path | None, spec: TaskSpec, seed: int) -> tuple[dict[int, Episode], dict[int, str], int, float]:
    """What an earlier, interrupted call saved for this request; nothing if absent or unusable."""
    fresh = ({}, {}, seed, 0.0)
    if path is None or not path.exists():
        return fresh
    try:
        dataset = DemoDataset.load(path)
    except BenchError:
        return fresh  # a damaged partial file is redone, not trusted
    m = dataset.meta
    if not m.get("partial") or (m.get("env_id"), m.get("control_mode"), m.get("first_seed")) != (
            spec.env_id, spec.control_mode, seed) or any(e.seed is None for e in dataset.episodes):
        return fresh
    kept = {int(e.seed): e for e in dataset.episodes}
    return kept, {int(k): v for k, v in m["failures"].items()}, int(m["next_seed"]), float(m["seconds"])


@contextlib.contextmanager
def _worker_pool(workers: int, env_id: str, control_mode: str) -> Iterator[ProcessPoolExecutor]:
    """Worker processes (spawned: SAPIEN and the planner are not fork-safe), stopped at once on
    the way out, whether the demos are complete, a worker failed or the user interrupted."""
    pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_init_worker,
                               initargs=(env_id, control_mode))
    try:
        yield pool
    except BrokenProcessPool:
        raise EnvironmentProblem(
            f"a demo worker process for {env_id} died (it crashed or was killed, e.g. for lack of "
            "memory; then fewer --workers help)") from None
    finally:
        # No public handles to the workers or the manager thread before 3.14.
        processes = list((getattr(pool, "_processes", None) or {}).values())
        manager = getattr(pool, "_executor_manager_thread", None)
        pool.shutdown(wait=False, cancel_futures=True)  # forgets the manager thread
        for process in processes:
            process.terminate()
        for process in processes:
            process.join()
        # Join the manager thread too: left running, it may close its wake-up pipe while the
        # interpreter's exit hook writes to it (EBADF, a traceback at exit on CPython 3.11). Its
        # workers are gone, so it ends at once; the timeout only guards against a hang.
        if manager is not None:
            manager.join(timeout=30)


def _progress_bar(total: int, label: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=f"demos {label}", unit="demo",
                disable=not enabled or not sys.stderr.isatty())

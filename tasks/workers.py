"""Where a ``VecTaskEnv``'s simulators live: in this process, or in worker processes.

Both pools answer the same three batched calls, ``reset(indices, seeds)``, ``step(indices,
actions)`` and ``renew()``, with results in the order of ``indices``; ``VecTaskEnv`` keeps every
rule of the env contract (seeds, auto-reset, final observations, episode records) on its side,
so the workers change where a simulator steps, never what it returns. Env i lives in worker
i mod W; a step sends each worker its envs' actions at once and then collects the answers, so W
simulators step at the same time (``engine.env_workers``, for nodes with more cores than runs).

Workers are spawned (not forked: simulators and BLAS threads do not survive a fork), build
their envs from a picklable factory, run torch on one thread, and leave when told to or when
the parent's end of their pipe closes (a killed run leaves no workers behind). A run's forked
evaluation worker (``engine.eval_worker``) inherits the evaluation envs' pipes and is then the
only one that talks to those workers.
"""

from __future__ import annotations

import multiprocessing as mp
import traceback
from collections.abc import Callable, Sequence

import gymnasium as gym
import numpy as np

from tasks.errors import BenchError


class LocalEnvs:
    """The simulators in this process (``envs``: the gymnasium envs, in index order)."""

    def __init__(self, make: Callable[[], gym.Env] | None, envs: list[gym.Env]):
        self._make, self.envs = make, envs

    def __len__(self) -> int:
        return len(self.envs)

    def reset(self, indices: Sequence[int], seeds: Sequence[int]) -> list[np.ndarray]:
        return [self.envs[i].reset(seed=int(s))[0] for i, s in zip(indices, seeds, strict=True)]

    def step(self, indices: Sequence[int], actions: np.ndarray) -> list[tuple]:
        return [self.envs[i].step(actions[i]) for i in indices]

    def renew(self) -> None:
        if self._make is None:
            return
        for i, env in enumerate(self.envs):
            env.close()
            self.envs[i] = self._make()

    def close(self) -> None:
        for env in self.envs:
            env.close()


def _serve(conn, make: Callable[[], gym.Env], count: int) -> None:
    """A worker: ``count`` envs from ``make``, answering (command, argument) messages."""
    import torch

    torch.set_num_threads(1)
    envs: list[gym.Env] = []
    try:
        try:
            envs = [make() for _ in range(count)]
        except Exception:  # noqa: BLE001 - building the envs failed: the parent raises it
            _send(conn, ("error", traceback.format_exc()))
            return
        reply = ("ok", None)
        while _send(conn, reply):
            try:
                command, argument = conn.recv()
            except (EOFError, OSError):  # the parent is gone
                return
            try:
                if command == "reset":
                    answer = [envs[j].reset(seed=int(s))[0] for j, s in argument]
                elif command == "step":
                    answer = [envs[j].step(a) for j, a in argument]
                elif command == "renew":
                    for env in envs:
                        env.close()
                    envs = [make() for _ in range(count)]
                    answer = None
                elif command == "close":
                    _send(conn, ("ok", None))
                    return
                else:
                    raise ValueError(f"unknown worker command {command!r}")
                reply = ("ok", answer)
            except Exception:  # noqa: BLE001 - the parent raises it with the worker's traceback
                reply = ("error", traceback.format_exc())  # and the worker serves on
    finally:
        for env in envs:
            env.close()


def _send(conn, message) -> bool:
    """Send ``message``; False when nobody reads any more (a parent gone, or an evaluation
    worker killed while it drove these envs)."""
    try:
        conn.send(message)
        return True
    except OSError:
        return False


class WorkerEnvs:
    """``num_envs`` simulators spread over ``workers`` spawned processes (env i in worker i mod W).

    Args:
        make: builds one env; must be picklable (a module-level function or a ``functools.partial``).
        num_envs: how many envs.
        workers: how many processes (at most ``num_envs``).
    """

    def __init__(self, make: Callable[[], gym.Env], num_envs: int, workers: int):
        if workers < 1:
            raise BenchError(f"env workers must be >= 1, got {workers}")
        self.num_envs, self.workers = num_envs, min(workers, num_envs)
        context = mp.get_context("spawn")
        self._conns, self._procs = [], []
        try:
            for w in range(self.workers):
                parent, child = context.Pipe()
                count = len(range(w, num_envs, self.workers))
                proc = context.Process(target=_serve, args=(child, make, count), daemon=True,
                                       name=f"bench-env-worker-{w}")
                proc.start()
                child.close()
                self._conns.append(parent)
                self._procs.append(proc)
            for w in range(self.workers):
                self._answer(w)
        except BaseException:
            self.close()
            raise

    def __len__(self) -> int:
        return self.num_envs

    def _answer(self, w: int):
        try:
            status, value = self._conns[w].recv()
        except (EOFError, OSError):
            raise BenchError(f"env worker {w} died (exit code {self._procs[w].exitcode})") from None
        if status == "error":
            raise BenchError(f"env worker {w} failed:\n{value.rstrip()}")
        return value

    def _scatter(self, command: str, items: list[tuple[int, object]]) -> list:
        """Send each worker its envs' items, then gather the answers back into ``items``' order."""
        per_worker: dict[int, list[tuple[int, object]]] = {}
        order: dict[int, list[int]] = {}
        for position, (i, value) in enumerate(items):
            per_worker.setdefault(i % self.workers, []).append((i // self.workers, value))
            order.setdefault(i % self.workers, []).append(position)
        for w, payload in per_worker.items():
            self._conns[w].send((command, payload))
        results: list = [None] * len(items)
        for w, positions in order.items():
            for position, answer in zip(positions, self._answer(w), strict=True):
                results[position] = answer
        return results

    def reset(self, indices: Sequence[int], seeds: Sequence[int]) -> list[np.ndarray]:
        return self._scatter("reset", list(zip(indices, seeds, strict=True)))

    def step(self, indices: Sequence[int], actions: np.ndarray) -> list[tuple]:
        return self._scatter("step", [(i, actions[i]) for i in indices])

    def renew(self) -> None:
        for conn in self._conns:
            conn.send(("renew", None))
        for w in range(self.workers):
            self._answer(w)

    def close(self) -> None:
        for w, conn in enumerate(self._conns):
            try:
                if self._procs[w].is_alive():
                    conn.send(("close", None))
                    if conn.poll(10):  # its envs closed
                        conn.recv()
            except (OSError, EOFError, BrokenPipeError):
                pass
            conn.close()
        for proc in self._procs:
            proc.join(timeout=10)
            if proc.is_alive():
                proc.kill()
        self._conns, self._procs = [], []

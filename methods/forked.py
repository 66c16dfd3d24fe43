"""A forked copy of the process that serves requests one at a time while the parent goes on
(``engine.eval_worker``: the run's evaluations beside its training).

A fork copies the whole process (the method, its frozen base, the evaluation envs), so the
child needs no recipe to rebuild them, and it keeps its envs from one request to the next, as
the run would: a reused ManiSkill simulator carries state across ``reset(seed)``. Envs stepped
in worker processes come along as their pipes, which the parent then leaves to the child. The child runs
one torch thread (OpenMP cannot start threads in a child forked after the parent used them: it
hangs), dies with its parent (a killed run leaves nothing behind holding its files), and its
errors come back as errors.
"""

from __future__ import annotations

import ctypes
import os
import pickle
import queue
import signal
import sys
import threading
import traceback
from collections.abc import Callable
from multiprocessing.connection import Connection, Pipe

import torch

_PR_SET_PDEATHSIG = 1


class ForkedWorker:
    """``ForkedWorker(handle)`` forks a child that answers each ``submit(request)`` with
    ``handle(request)``, in order; ``done()`` says whether the next reply is in (without
    waiting), ``reply()`` waits for it and returns it, or raises the child's error."""

    def __init__(self, handle: Callable[[object], object]):
        self.pending = 0
        parent = os.getpid()
        for stream in (sys.stdout, sys.stderr):
            stream.flush()
        mine, theirs = Pipe()
        pid = os.fork()
        if pid == 0:  # the child: never returns into the parent's code
            mine.close()
            os._exit(_serve(theirs, handle, parent))
        theirs.close()
        self.pid, self._conn = pid, mine
        # requests go out from a thread: a busy child reads none, and a parent blocked writing to
        # it while the child blocks writing its reply would be a deadlock
        self._outbox: queue.Queue[bytes | None] = queue.Queue()
        self._sender = threading.Thread(target=self._send_all, daemon=True)
        self._sender.start()

    def submit(self, request: object) -> None:
        """Queue ``request``: pickled now (the values as they are now), sent when the child reads."""
        self._outbox.put(_dumps(request))
        self.pending += 1

    def _send_all(self) -> None:
        while (data := self._outbox.get()) is not None:
            try:
                self._conn.send_bytes(data)
            except OSError:  # the child is gone: reply() says how
                return

    def done(self) -> bool:
        return self.pending > 0 and self._conn.poll()

    def reply(self) -> object:
        if not self.pending:
            raise RuntimeError("nothing was submitted to the forked worker")
        try:
            kind, value = pickle.loads(self._conn.recv_bytes())
        except EOFError:
            raise RuntimeError(f"the forked worker died ({self._status()})") from None
        self.pending -= 1
        if kind == "error":
            raise RuntimeError(f"the forked worker failed: {value}")
        return value

    def close(self) -> None:
        """Stop the child (at once: a reply nobody will read is not waited for)."""
        if self.pid is not None:
            try:
                os.kill(self.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            os.waitpid(self.pid, 0)
            self.pid = None
        self._outbox.put(None)  # a sender blocked on the dead child's socket has had its error
        self._sender.join(timeout=5)
        self._conn.close()

    def _status(self) -> str:
        _, status = os.waitpid(self.pid, 0)
        self.pid = None
        if os.WIFSIGNALED(status):
            return f"signal {signal.Signals(os.WTERMSIG(status)).name}"
        return f"exit code {os.WEXITSTATUS(status)}"


def _dumps(value: object) -> bytes:
    """Plain pickle: a copy of every tensor as it is now. (``Connection.send`` pickles tensors as
    handles to shared memory, so the child would read weights the parent goes on training.)"""
    return pickle.dumps(value, protocol=pickle.HIGHEST_PROTOCOL)


def _serve(conn: Connection, handle: Callable[[object], object], parent: int) -> int:
    try:
        if sys.platform.startswith("linux"):
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
        if os.getppid() != parent:  # the parent died before the signal was armed
            return 1
        torch.set_num_threads(1)
        while True:
            try:
                request = pickle.loads(conn.recv_bytes())
            except EOFError:  # the parent closed its end
                return 0
            try:
                reply = ("ok", handle(request))
            except BaseException as e:  # noqa: BLE001 - every failure goes back to the parent
                reply = ("error", f"{type(e).__name__}: {e}\n{traceback.format_exc()}")
            conn.send_bytes(_dumps(reply))
            for stream in (sys.stdout, sys.stderr):  # what the request printed, before os._exit
                stream.flush()
    except BaseException:  # noqa: BLE001
        return 2

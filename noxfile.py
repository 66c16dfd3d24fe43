"""Developer sessions: `nox -s tests` (everything), `nox -s fast` (no slow tests), `nox -s lint`."""

import os

import nox

nox.options.sessions = ["lint", "tests"]

# One torch thread unless the caller says otherwise: the test models are tiny, and on a busy
# 2-core machine torch's default 2 OpenMP threads thrash (measured: tests/methods 70 s -> 23 s,
# the BeT determinism test 173 s -> 10 s).
THREADS = {} if "OMP_NUM_THREADS" in os.environ else {"OMP_NUM_THREADS": "1"}


def _install(session: nox.Session) -> None:
    # torch first and pinned, so pip keeps the CPU build instead of pulling a CUDA wheel.
    session.install("torch==2.13.0")
    session.install("-e", ".[dev]")


@nox.session
def tests(session: nox.Session) -> None:
    _install(session)
    session.run("pytest", *session.posargs, env=THREADS)


@nox.session
def fast(session: nox.Session) -> None:
    """The suite without tests marked slow (each over ~20 s); extra arguments go to pytest."""
    _install(session)
    session.run("pytest", "-m", "not slow", *session.posargs, env=THREADS)


@nox.session
def lint(session: nox.Session) -> None:
    session.install("ruff")
    session.run("ruff", "check", "bench", "methods", "tasks", "tests", "noxfile.py")

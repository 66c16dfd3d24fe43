"""Developer sessions: `nox -s tests`, `nox -s lint`."""

import nox

nox.options.sessions = ["lint", "tests"]


@nox.session
def tests(session: nox.Session) -> None:
    # torch first and pinned, so pip keeps the CPU build instead of pulling a CUDA wheel.
    session.install("torch==2.13.0")
    session.install("-e", ".[dev]")
    session.run("pytest", *session.posargs)


@nox.session
def lint(session: nox.Session) -> None:
    session.install("ruff")
    session.run("ruff", "check", "bench", "methods", "tasks", "tests", "noxfile.py")

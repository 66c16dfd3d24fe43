"""Developer sessions: `nox -s tests` (everything), `nox -s fast` (no slow tests), `nox -s lint`."""

import nox

nox.options.sessions = ["lint", "tests"]  # tests/conftest.py defaults torch to one thread


def _install(session: nox.Session) -> None:
    # torch first and pinned, so pip keeps the CPU build instead of pulling a CUDA wheel.
    session.install("torch==2.13.0")
    session.install("-e", ".[dev]")


@nox.session
def tests(session: nox.Session) -> None:
    _install(session)
    session.run("pytest", *session.posargs)


@nox.session
def fast(session: nox.Session) -> None:
    """The suite without tests marked slow (each over ~20 s); extra arguments go to pytest."""
    _install(session)
    session.run("pytest", "-m", "not slow", *session.posargs)


@nox.session
def lint(session: nox.Session) -> None:
    session.install("ruff")
    session.run("ruff", "check", "bench", "methods", "tasks", "tests", "noxfile.py")

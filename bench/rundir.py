"""The run directory: its layout, its files, who writes it, and what state it is in.

This module is the only one that knows the on-disk format of a run; everything else asks it.

    OUT/<task>/<method>/<variant>/seed=<k>/
        config.json          the fully resolved config
        run.json             identity, provenance, status, error, resumes, extensions, summary
        eval.csv             one row per evaluation
        train.csv            long format: env_step, wall_time, key, value
        checkpoints/last.pt  everything needed to resume exactly
        log.txt              the run's stderr when a sweep runs it
        .lock                held (flock) by the one process writing the run
        DONE                 written last
    OUT/sweep.json           every run a sweep asked for in OUT
    OUT/slurm_jobs.json      SLURM job id of each submitted run
    OUT/.sweep.lock          held (flock) while a sweep merges its runs into sweep.json

Every file is written whole (temp file, fsync, rename), so a reader never sees half a file; a
reader still checks what it reads (a disk, a copy or a person can damage a file) and names
the damage instead of reading it as data.
"""

from __future__ import annotations

import atexit
import contextlib
import csv
import errno
import fcntl
import io
import json
import math
import os
import shutil
import socket
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from tasks.errors import BenchError, EnvironmentProblem

CONFIG, INFO, EVALS, TRAIN, DONE, LOG, LOCK = ("config.json", "run.json", "eval.csv", "train.csv", "DONE",
                                               "log.txt", ".lock")
CHECKPOINT = Path("checkpoints") / "last.pt"
SWEEP, SLURM_JOBS = "sweep.json", "slurm_jobs.json"
SWEEP_LOCK = ".sweep.lock"  # held while a sweep merges its runs into sweep.json
EVAL_COLUMNS = ("env_step", "success_once", "success_at_end", "return", "length")
TRAIN_COLUMNS = ("env_step", "wall_time", "key", "value")
STALE_SECONDS = 1800  # a "running" run on another host whose files have not changed for this long


class Damaged(Exception):
    """A run file that cannot be read as what it should be."""

    def __init__(self, path: Path, reason: str):
        super().__init__(f"{path}: {reason}")
        self.path, self.reason = path, reason


def run_path(out: str | Path, task: str, method: str, variant: str, seed: int) -> Path:
    """Where a run of a sweep lives (the one place this layout is built)."""
    return Path(out) / task / method / variant / f"seed={seed}"


def layout_root(run_dir: Path, task: str | None) -> Path | None:
    """The OUT of ``run_path`` that ``run_dir`` sits in (its sweep's folder, or a folder of
    ``bench train`` runs), or None where the path does not follow the layout."""
    run_dir = Path(run_dir)
    task_parts = tuple(task.split("/")) if task else None
    depth = 3 + (len(task_parts) if task_parts else 2)  # the task's parts, METHOD, VARIANT, seed=K
    if not run_dir.name.startswith("seed=") or len(run_dir.parts) <= depth:
        return None
    if task_parts and run_dir.parts[-depth:-3] != task_parts:
        return None
    return run_dir.parents[depth - 1]


# ---- writing ----------------------------------------------------------------------------------

class WriteFailed(EnvironmentProblem):
    """A file could not be written (full disk, read-only or failing filesystem, permissions)."""


# Fault injection for the tests (tests/faults): BENCH_FAULT=enospc:K fails this process's K-th
# write with ENOSPC, kill:K kills the process (as kill -9 would) just before it, count:0 prints
# how many writes the process made when it exits.
_FAULT = os.environ.get("BENCH_FAULT", "")
_writes = 0


def _inject_fault() -> None:
    global _writes
    if not _FAULT:
        return
    _writes += 1
    kind, _, k = _FAULT.partition(":")
    if kind == "count" and _writes == 1:
        atexit.register(lambda: print(f"bench: writes: {_writes}", file=sys.stderr, flush=True))
    if kind != "count" and _writes == int(k):
        if kind == "kill":
            os._exit(137)
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def atomic_write(path: Path, data: str | bytes) -> None:
    """Replace ``path`` with ``data`` all at once: a crash leaves the old file or the new one.
    An I/O error leaves the old file too and becomes one ``WriteFailed`` line (exit 1)."""
    path = Path(path)
    _writable(path.parent)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        _inject_fault()
        with open(tmp, "wb") as f:
            f.write(data.encode() if isinstance(data, str) else data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as error:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        raise write_failed(path, error) from None


def write_failed(path: Path, error: OSError) -> WriteFailed:
    """The one line for an I/O error writing ``path``: what failed and the free space there."""
    try:
        free = f"{shutil.disk_usage(Path(path).parent).free / 1024:,.0f} KB free there"
    except OSError:
        free = "free space unknown"
    return WriteFailed(f"cannot write {path}: {error.strerror or error} ({free}); nothing already written "
                       "was changed, and the run resumes from its last checkpoint once this is fixed")


def atomic_save(obj, path: Path) -> None:
    """``torch.save`` with the same all-or-nothing guarantee."""
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    atomic_write(path, buffer.getvalue())


def write_json(path: Path, obj) -> None:
    atomic_write(path, json.dumps(obj, indent=2) + "\n")


def csv_text(rows: list[dict]) -> str:
    columns: list[str] = []
    for row in rows:
        columns += [k for k in row if k not in columns]
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return text.getvalue()


def _writable(folder: Path) -> None:
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise BenchError(f"cannot create {folder}: {error.strerror}; choose another --out") from None
    if not os.access(folder, os.W_OK):
        raise BenchError(f"cannot write to {folder}: permission denied; choose another --out")


# ---- reading, checked -------------------------------------------------------------------------

def read_json(path: Path) -> dict:
    try:
        value = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise Damaged(Path(path), f"not valid JSON ({error})") from None
    if not isinstance(value, dict):
        raise Damaged(Path(path), "not a JSON object")
    return value


def read_csv_rows(path: Path, required: tuple[str, ...], finite: tuple[str, ...] = ()) -> list[dict]:
    """The rows of a CSV written by ``csv_text``, checked: the header has ``required``, every row
    is complete (a torn last line is damage, not a short row), ``finite`` columns are numbers."""
    path = Path(path)
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise Damaged(path, "not text") from None
    if text and not text.endswith("\n"):
        raise Damaged(path, "last row is incomplete (the file was cut mid-line)")
    reader = csv.DictReader(io.StringIO(text))
    header = reader.fieldnames or []
    missing = [c for c in required if c not in header]
    if missing:
        raise Damaged(path, f"missing columns {missing}")
    rows = []
    for line, row in enumerate(reader, start=2):
        if None in row or any(v is None for v in row.values()):
            raise Damaged(path, f"row {line} has {'too many' if None in row else 'too few'} fields")
        for key in finite:
            try:
                value = float(row[key])
            except ValueError:
                raise Damaged(path, f"row {line}: {key}={row[key]!r} is not a number") from None
            if not math.isfinite(value):
                raise Damaged(path, f"row {line}: {key}={row[key]} is not finite")
        rows.append(row)
    return rows


def read_evals(run_dir: Path) -> list[dict]:
    """eval.csv, checked (steps strictly increasing, metrics finite); [] when absent."""
    path = Path(run_dir) / EVALS
    if not path.exists():
        return []
    rows = read_csv_rows(path, EVAL_COLUMNS, finite=EVAL_COLUMNS)
    steps = [float(r["env_step"]) for r in rows]
    if any(b <= a for a, b in zip(steps, steps[1:])):
        raise Damaged(path, "env_step is not increasing")
    return rows


def eval_grid(totals: list[int], every: int) -> list[int]:
    """The evaluation steps of a run: 0, every, 2 every, ... and its last step; ``totals`` lists
    the run's budget and those it had before each extension (each ended with an evaluation)."""
    grid, step = [0], 0
    for total in sorted(totals):
        while step < total:
            step = min(step + every, total)
            grid.append(step)
    return grid


# ---- ownership: one writer per run --------------------------------------------------------------

class RunLock:
    """An exclusive OS lock on a run directory, held for the life of the writing process (a
    killed holder releases it). A second writer gets one line naming the holder; the new holder
    removes the temp files a killed writer left (``atomic_write``'s, never renamed)."""

    def __init__(self, run_dir: Path):
        self.path = Path(run_dir) / LOCK
        self._file = None

    def acquire(self) -> RunLock:
        _writable(self.path.parent)
        f = open(self.path, "a+")
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.close()
            who = holder(self.path.parent) or {}
            raise BenchError(f"{self.path.parent} is being written by another process "
                             f"(pid {who.get('pid', '?')} on {who.get('host', '?')}); wait for it or stop it") from None
        f.seek(0)
        f.truncate()
        f.write(json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                            "since": time.strftime("%Y-%m-%dT%H:%M:%S")}))
        f.flush()
        self._file = f
        for stale in self.path.parent.glob(".*.tmp"):  # a killed writer's half of an atomic write
            stale.unlink(missing_ok=True)
        return self

    def release(self) -> None:
        if self._file is not None:
            run_dir = self.path.parent
            if [p.name for p in run_dir.iterdir()] == [LOCK]:  # nothing was written (a run that failed
                self.path.unlink(missing_ok=True)              # before starting): leave no directory
                with contextlib.suppress(OSError):
                    run_dir.rmdir()
            self._file.close()  # closing drops the flock
            self._file = None

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def holder(run_dir: Path) -> dict | None:
    """{pid, host, since} of the process holding the run's lock, or None if nobody holds it."""
    path = Path(run_dir) / LOCK
    try:
        f = open(path)
    except OSError:
        return None
    with f:
        try:
            fcntl.flock(f, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except OSError:
            try:
                return json.loads(f.read() or "{}") or {"pid": "?", "host": "?"}
            except json.JSONDecodeError:
                return {"pid": "?", "host": "?"}
        fcntl.flock(f, fcntl.LOCK_UN)
        return None


# ---- state ------------------------------------------------------------------------------------

@dataclass
class RunState:
    """What a run directory says about its run.

    status: pending | running | done | failed | interrupted | killed | stale | damaged.
    problems: why it is damaged (files by path and reason); empty otherwise.
    """

    run_dir: Path
    status: str
    error: str | None = None
    info: dict = field(default_factory=dict)
    config: dict = field(default_factory=dict)
    evals: list[dict] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    @property
    def engine(self) -> dict:
        """The ``engine`` section of the stored config (empty if there is none)."""
        return self.config.get("config", {}).get("engine", {})


def inspect(run_dir: Path) -> RunState:
    """Read and check a run directory (never raises for a damaged one: it says so)."""
    run_dir = Path(run_dir)
    state = RunState(run_dir, "pending")
    for name, attr in ((INFO, "info"), (CONFIG, "config")):
        try:
            setattr(state, attr, read_json(run_dir / name))
        except FileNotFoundError:
            pass
        except Damaged as damage:
            state.problems.append(str(damage))
    try:
        state.evals = read_evals(run_dir)
    except Damaged as damage:
        state.problems.append(str(damage))
    done = (run_dir / DONE).exists()
    if done and not state.problems:
        state.problems += _done_consistency(run_dir, state)
    if state.problems:
        state.status, state.error = "damaged", "; ".join(state.problems)
        return state
    if done:
        state.status = "done"
        return state
    state.status = state.info.get("status", "pending")
    state.error = state.info.get("error")
    if state.status == "done":  # run.json got as far as done, DONE itself was never written
        state.status, state.error = "interrupted", f"finished, but {DONE} was not written"
    if state.status == "running":
        state.status = _running_or_not(run_dir, state.info)
    return state


def _done_consistency(run_dir: Path, state: RunState) -> list[str]:
    """A DONE run must have the whole evaluation grid its config asks for."""
    if not state.info:
        return [f"{run_dir / INFO}: missing in a finished run"]
    total, every = state.engine.get("total_steps"), state.engine.get("eval_every")
    if not (isinstance(total, int) and isinstance(every, int)):
        return [f"{run_dir / CONFIG}: no engine.total_steps / eval_every"]
    want = eval_grid([e["from"] for e in state.info.get("extensions", [])] + [total], every)
    have = [int(float(r["env_step"])) for r in state.evals]
    if have != want:
        return [f"{run_dir / EVALS}: {len(have)} evaluations, the config asks for {len(want)} "
                f"(steps 0..{total} every {every})"]
    return []


def _running_or_not(run_dir: Path, info: dict) -> str:
    """A run that says "running" but may not be (kill -9, node lost): its lock tells on a
    shared filesystem; a run of this host whose lock is free was killed; on another host
    whose lock cannot be seen, files unchanged for 30 min mean stale."""
    if holder(run_dir) is not None:
        return "running"
    if info.get("provenance", {}).get("host") == socket.gethostname():
        return "killed"
    return "stale" if time.time() - _last_write(run_dir) > STALE_SECONDS else "running"


def is_held(run_dir: Path) -> bool:
    """Whether a live process holds this run now (a sweep skips it)."""
    return holder(run_dir) is not None


def _last_write(run_dir: Path) -> float:
    paths = [run_dir / n for n in (INFO, TRAIN, EVALS, CHECKPOINT)]
    return max((p.stat().st_mtime for p in paths if p.exists()), default=0.0)


def find_runs(root: str | Path) -> list[Path]:
    root = Path(root)
    if not root.exists():
        raise BenchError(f"results directory not found: {root}")
    found = {p.parent for name in (INFO, CONFIG) for p in root.rglob(name) if ".submitit" not in p.parts}
    return sorted(found)


# ---- the sink the engine writes through -----------------------------------------------------

class RunFiles:
    """What the online engine writes into a run directory (metrics, checkpoint)."""

    def __init__(self, run_dir: Path):
        self.run_dir = Path(run_dir)

    def write_evals(self, rows: list[dict]) -> None:
        atomic_write(self.run_dir / EVALS, csv_text(rows))

    def write_train(self, rows: list[dict]) -> None:
        atomic_write(self.run_dir / TRAIN, csv_text(rows))

    def save_checkpoint(self, state: dict) -> None:
        (self.run_dir / CHECKPOINT).parent.mkdir(parents=True, exist_ok=True)
        atomic_save(state, self.run_dir / CHECKPOINT)

    def load_checkpoint(self) -> dict | None:
        path = self.run_dir / CHECKPOINT
        if not path.exists():
            return None
        try:
            return torch.load(path, map_location="cpu", weights_only=True)
        except Exception as error:  # a truncated or foreign file: start over rather than crash
            raise Damaged(path, f"unreadable checkpoint ({type(error).__name__})") from None


# ---- sweep manifests ------------------------------------------------------------------------

def read_sweep(out: Path) -> dict:
    """OUT/sweep.json: {"argv", "skipped", "runs": [{task, method, variant, seed, args}]}."""
    path = Path(out) / SWEEP
    if not path.exists():
        return {"runs": []}
    manifest = read_json(path)
    manifest["runs"] = [_manifest_entry(r) for r in manifest.get("runs", [])]
    manifest["runs"] = [r for r in manifest["runs"] if r]
    return manifest


def _manifest_entry(entry) -> dict | None:
    if isinstance(entry, dict):
        return entry
    try:  # written before entries were records: a `bench train` argument list
        run_dir = Path(entry[entry.index("--out") + 1])
        return {"task": entry[1], "method": entry[entry.index("--method") + 1], "variant": run_dir.parent.name,
                "seed": int(entry[entry.index("--seed") + 1]), "args": entry}
    except (ValueError, IndexError, TypeError):
        return None


def write_sweep(out: Path, argv: list[str], skipped: list, runs: list[dict]) -> None:
    """Add ``runs`` to OUT/sweep.json (every run ever asked for in OUT). Sweeps started side by
    side into one OUT take turns (a flock on OUT/.sweep.lock), so none loses another's runs."""
    Path(out).mkdir(parents=True, exist_ok=True)
    with open(Path(out) / SWEEP_LOCK, "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            earlier = read_sweep(out)["runs"]
        except Damaged:
            earlier = []  # rebuilt from this sweep; the runs themselves are untouched
        merged = {_key(r): r for r in earlier}
        merged.update((_key(r), r) for r in runs)  # a run asked for again keeps its place: stable diffs
        write_json(Path(out) / SWEEP, {"argv": argv, "skipped": skipped, "runs": list(merged.values())})


def _key(run: dict) -> tuple:
    return run["task"], run["method"], run["variant"], run["seed"]


def record_slurm_jobs(out: Path, jobs: list[dict]) -> None:
    path = Path(out) / SLURM_JOBS
    previous = read_slurm_jobs(out)
    atomic_write(path, json.dumps(previous + jobs, indent=2))


def read_slurm_jobs(out: Path) -> list[dict]:
    path = Path(out) / SLURM_JOBS
    if not path.exists():
        return []
    try:
        jobs = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return []
    return jobs if isinstance(jobs, list) else []

"""Where a sweep's runs execute: a bounded local pool, or SLURM job arrays through submitit.

Every run is one ``bench train`` with its own directory; ``bench train`` itself skips a done run
and resumes a partial one, so executing a sweep again (after a crash, a kill -9, a requeue) only
does the missing work. Nothing two runs share is written while they run.
"""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from bench import rundir
from bench.sweep import RunSpec
from tasks.errors import BenchError


def _threads_per_job(jobs: int) -> int:
    return max(1, (os.cpu_count() or 1) // jobs)


def _train_command(spec: RunSpec, out: Path, base_ckpt: str | None, code: str | None = None) -> list[str]:
    """``bench train`` for ``spec``; with ``code``, importing bench from that snapshot."""
    args = spec.train_args(out) + (["--base-ckpt", base_ckpt] if base_ckpt else [])
    if code is None:
        return [sys.executable, "-m", "bench.cli", *args]
    entry = f"import sys; sys.path.insert(0, {code!r}); from bench.cli import main; sys.exit(main(sys.argv[1:]))"
    return [sys.executable, "-c", entry, *args]


CODE_PACKAGES = ("bench", "methods", "tasks")


def snapshot_code(out: Path) -> Path:
    """A frozen copy of the code under ``out/.submitit/code/<hash>/`` with the git state at
    submission: queued and requeued jobs run what was submitted, not what the tree holds when
    they start (submitit pitfall: code is imported by reference)."""
    import hashlib
    import shutil
    import tempfile

    from bench.training import SNAPSHOT_FILE, git_state

    root = Path(__file__).resolve().parents[1]
    files = sorted(p for pkg in CODE_PACKAGES for p in (root / pkg).rglob("*.py"))
    digest = hashlib.sha1(b"".join(str(p.relative_to(root)).encode() + p.read_bytes() for p in files)).hexdigest()
    target = out / ".submitit" / "code" / digest[:12]
    if target.exists():
        return target
    staging = None
    try:  # built aside and renamed into place: a failed copy leaves no half snapshot
        target.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(dir=target.parent))
        for path in files:
            (staging / path.relative_to(root)).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(path, staging / path.relative_to(root))
        (staging / SNAPSHOT_FILE).write_text(json.dumps(git_state(root)))
    except OSError as error:
        if staging is not None:
            shutil.rmtree(staging, ignore_errors=True)
        raise rundir.write_failed(target, error) from None
    try:
        staging.rename(target)
    except OSError:  # another submission made the same snapshot first
        shutil.rmtree(staging, ignore_errors=True)
    return target


@dataclass
class Outcome:
    spec: RunSpec
    status: str
    error: str | None
    seconds: float


class LocalPool:
    """At most ``jobs`` runs at once, each a subprocess with ``cores // jobs`` torch threads.

    (submitit's LocalExecutor starts every job at once, which is why this exists.)
    """

    def __init__(self, jobs: int, threads: int | None = None, progress: bool | None = None,
                 log_every: float = 60.0):
        if jobs < 1:
            raise BenchError(f"--jobs must be >= 1, got {jobs}")
        self.jobs = jobs
        self.threads = threads or _threads_per_job(jobs)
        self.progress = sys.stderr.isatty() if progress is None else progress
        self.log_every = log_every  # seconds between progress lines when stderr is not a terminal

    def run(self, specs: list[RunSpec], out: Path, base_ckpts: dict[tuple[str, str], str]) -> list[Outcome]:
        todo = [s for s in specs if _status(s, out)[0] != "done"]
        outcomes = [Outcome(s, "done", None, 0.0) for s in specs if s not in todo]
        running: dict[subprocess.Popen, tuple[RunSpec, float]] = {}
        env = dict(os.environ, OMP_NUM_THREADS=str(self.threads), MKL_NUM_THREADS=str(self.threads),
                   OPENBLAS_NUM_THREADS=str(self.threads))
        start = time.perf_counter()
        total = len(specs)
        self._report(outcomes, running, total, start, final=False)
        shown = time.perf_counter()
        try:
            while todo or running:
                while todo and len(running) < self.jobs:
                    spec = todo.pop(0)
                    run_dir = spec.run_dir(out)
                    if rundir.is_held(run_dir):  # another process (another sweep) writes it
                        print(f"[sweep] skipped, running in another process: {spec.label}", file=sys.stderr)
                        outcomes.append(Outcome(spec, "skipped", "running in another process", 0.0))
                        continue
                    run_dir.mkdir(parents=True, exist_ok=True)
                    log = open(run_dir / rundir.LOG, "a")
                    proc = subprocess.Popen(_train_command(spec, out, base_ckpts.get((spec.task, spec.base))),
                                            stdout=subprocess.DEVNULL, stderr=log, env=env)
                    log.close()
                    running[proc] = (spec, time.perf_counter())
                time.sleep(0.2)
                if time.perf_counter() - shown >= (2.0 if self.progress else self.log_every):
                    shown = time.perf_counter()
                    self._report(outcomes, running, total, start, final=False, live=True, out=out)
                for proc in [p for p in running if p.poll() is not None]:
                    spec, began = running.pop(proc)
                    status, error = _status(spec, out)
                    if proc.returncode == 2 and (rundir.is_held(spec.run_dir(out)) or status == "done"):
                        # another sweep won the race for the run's lock (and may have finished it since)
                        status, error = "skipped", "run by another process"
                    elif proc.returncode != 0 and status in ("done", "running", "pending", "killed"):
                        status, error = "failed", _last_line(spec.run_dir(out) / rundir.LOG) or error
                    outcomes.append(Outcome(spec, status, error, time.perf_counter() - began))
                    self._report(outcomes, running, total, start, final=False, finished=outcomes[-1])
        except KeyboardInterrupt:
            for proc in running:
                proc.terminate()
            raise
        self._report(outcomes, running, total, start, final=True)
        return outcomes

    def _report(self, outcomes, running, total, start, final, finished: Outcome | None = None,
                live: bool = False, out: Path | None = None) -> None:
        done = sum(o.status == "done" for o in outcomes)
        failed = sum(o.status not in ("done", "skipped") for o in outcomes)
        timed = [o.seconds for o in outcomes if o.seconds > 0]
        remaining = total - len(outcomes) - len(running)
        eta = ""
        if timed and (remaining or running):
            seconds = sum(timed) / len(timed) * (remaining + len(running)) / self.jobs
            eta = f", ETA {seconds / 60:.0f} min"
        line = f"[sweep] {done}/{total} done, {len(running)} running, {failed} failed{eta}"
        if live:
            parts = [run_progress(spec, out) for spec, _ in running.values()]
            line += "".join(f" | {p}" for p in parts if p)
            if not self.progress:
                print(line, file=sys.stderr, flush=True)
                return
        if self.progress:
            print("\r" + line.ljust(72), end="\n" if final else "", file=sys.stderr, flush=True)
        elif finished is not None or final:
            what = f": {finished.spec.label} {finished.status}" if finished else ""
            if finished is not None and finished.error:
                what += f" ({finished.error})"
            print(line + what, file=sys.stderr, flush=True)


def run_progress(spec: RunSpec, out: Path) -> str:
    """One running run's progress from its own files: env steps of its total (in an offline
    phase, its updates so far), its last evaluation's success, and an ETA from its logged
    env-steps/s ('' before it has logged)."""
    run_dir = spec.run_dir(out)
    state = rundir.inspect(run_dir)
    total = state.engine.get("total_steps")
    try:
        rows = rundir.read_csv_rows(run_dir / rundir.TRAIN, rundir.TRAIN_COLUMNS)
    except (rundir.Damaged, OSError):
        rows = []
    steps = int(float(rows[-1]["env_step"])) if rows else (int(state.evals[-1]["env_step"]) if state.evals else 0)
    if not total:
        return ""
    text = f"{spec.method} seed={spec.seed}: {steps:,}/{total:,}"
    if state.evals:
        text += f", success {float(state.evals[-1]['success_once']):.2f}"
    last = {r["key"]: float(r["value"]) for r in rows}  # each key's latest value
    if steps == 0 and last.get("offline_updates", 0) < last.get("offline_total", 0):  # still in its offline phase
        done, todo = int(last["offline_updates"]), int(last["offline_total"])
        text += f", offline phase {done:,}/{todo:,} updates"
        if last.get("update_seconds"):
            text += f", ETA {(todo - done) * last['update_seconds'] / done / 60:.0f} min to its first env step"
    sps = [float(r["value"]) for r in rows if r["key"] == "sps"]
    if sps and sps[-1] > 0:
        text += f", ETA {(total - steps) / sps[-1] / 60:.0f} min"
    return text


def _status(spec: RunSpec, out: Path) -> tuple[str, str | None]:
    """The run's state; a done run that the spec asks more env steps of is ``short`` (to extend)."""
    state = rundir.inspect(spec.run_dir(out))
    if state.status == "done" and spec.steps is not None:
        total = state.engine.get("total_steps")
        if isinstance(total, int) and total < spec.steps:
            return "short", f"done at {total:,} env steps, {spec.steps:,} asked"
    return state.status, state.error


def _last_line(path: Path) -> str | None:
    try:
        lines = [line for line in path.read_text().splitlines() if line.strip()]
    except OSError:
        return None
    return lines[-1][-300:] if lines else None


# ---- SLURM ------------------------------------------------------------------------------------

class TrainJob:
    """One run as a submitit job; on timeout or preemption it is requeued and resumes."""

    def __init__(self, spec: RunSpec, out: str, base_ckpt: str | None, code: str | None = None):
        self.spec, self.out, self.base_ckpt, self.code = spec, out, base_ckpt, code
        self.cwd = os.getcwd()

    def __call__(self) -> dict:
        command = _train_command(self.spec, Path(self.out), self.base_ckpt, self.code)
        proc = subprocess.run(command, capture_output=True, text=True, cwd=self.cwd)
        status, error = _status(self.spec, Path(self.out))
        if proc.returncode != 0 and status != "done":
            last = proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else "bench train failed"
            raise RuntimeError(error or last)
        return {"run_dir": str(self.spec.run_dir(self.out)), "status": status}

    def checkpoint(self, *args, **kwargs):
        import submitit

        return submitit.helpers.DelayedSubmission(self)


@dataclass
class SlurmOptions:
    partition: str | None = None
    time_min: int = 60
    cpus: int = 2
    gpus: int = 0
    mem_gb: int = 8
    parallelism: int = 64
    account: str | None = None
    qos: str | None = None
    max_requeues: int = 3


def submit_slurm(specs: list[RunSpec], out: Path, base_ckpts: dict, options: SlurmOptions,
                 wait: bool = False) -> list[str]:
    """Submit the runs not yet done as one job array; returns the job ids (waits if asked)."""
    import submitit

    held = slurm_states(out)  # a run SLURM already holds is not submitted twice
    todo = [s for s in specs if _status(s, out)[0] != "done" and s.run_dir(out).resolve() not in held]
    if not todo:
        return []
    # The job process starts in the code snapshot, so unpickling the job imports the submitted
    # code; the run itself goes back to the submission directory (relative paths keep working).
    code = str(snapshot_code(out))
    executor = submitit.AutoExecutor(folder=str(out / ".submitit" / "%j"), cluster="slurm",
                                     slurm_max_num_timeout=options.max_requeues)
    params = dict(name=f"bench-{out.name}", timeout_min=int(options.time_min), cpus_per_task=options.cpus,
                  mem_gb=options.mem_gb, slurm_array_parallelism=options.parallelism,
                  slurm_setup=[f"export OMP_NUM_THREADS={options.cpus}", f"cd {shlex.quote(code)}"])
    if options.gpus:
        params["gpus_per_node"] = options.gpus
    if options.partition:
        params["slurm_partition"] = options.partition
    if options.account:
        params["slurm_account"] = options.account
    if options.qos:
        params["slurm_qos"] = options.qos
    executor.update_parameters(**params)
    jobs = executor.submit_array([TrainJob(s, str(out), base_ckpts.get((s.task, s.base)), code) for s in todo])
    ids = [job.job_id for job in jobs]
    rundir.record_slurm_jobs(out, [{"job_id": j.job_id, "run_dir": str(s.run_dir(out))} for j, s in zip(jobs, todo)])
    if wait:  # squeue, not submitit's watcher: it needs sacct, which small clusters lack
        last = None
        while True:
            held = slurm_states(out)
            states = [held.get(s.run_dir(out).resolve()) or _status(s, out)[0] for s in todo]
            line = "[sweep] " + ", ".join(f"{states.count(k)} {k}" for k in sorted(set(states)))
            if line != last:  # one line whenever the counts change
                print(line, file=sys.stderr, flush=True)
                last = line
            if not held:
                break
            time.sleep(5)
        for spec in todo:
            status, error = _status(spec, out)
            if status != "done":
                print(f"bench: {spec.label}: {status}" + (f" ({error})" if error else ""), file=sys.stderr)
    return ids


def slurm_states(out: str | Path) -> dict[Path, str]:
    """{run directory: queued | running} for the runs of ``out`` that SLURM still holds (from
    ``out/slurm_jobs.json`` and ``squeue``); empty without a manifest or without squeue."""
    jobs = rundir.read_slurm_jobs(Path(out))
    if not jobs:
        return {}
    try:
        listed = subprocess.run(["squeue", "-h", "-r", "-o", "%i %T"], capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        return {}
    states = dict(line.split() for line in listed.stdout.splitlines() if len(line.split()) == 2)
    names = {"PENDING": "queued", "REQUEUED": "queued", "RUNNING": "running", "COMPLETING": "running",
             "SUSPENDED": "queued"}
    return {Path(job["run_dir"]).resolve(): names[states[job["job_id"]]] for job in jobs
            if states.get(job["job_id"]) in names}

"""``bench reproduce RUN_DIR``: run a finished run again from its own records and compare.

A run records its resolved config, its base checkpoint (path and sha256), its demos, its CPU and
its package versions; on the same CPU and torch build the same seed gives the same numbers. This
reruns it in a scratch directory (its whole budget, or its first ``steps`` env steps) and
compares, row by row, its evaluations and its training log less the entries that time the
machine. A rerun that matches can leave its checkpoints in the stored run's directory
(``keep_checkpoints``): checkpoints are not in git, and this is how a committed study gets back
the final policies that ``bench smoothness`` rolls out.
"""

from __future__ import annotations

import importlib.metadata
import shutil
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from bench import rundir
from bench.results import VERSIONED, version_mix
from bench.training import cpu_model, cpu_signature, file_sha256, stored_overrides, train_online
from tasks.errors import BenchError

EVAL_COMPARED = ("env_step", "env_steps_actual", "policy", "success_once", "success_at_end", "return", "length",
                 "episodes")


@dataclass
class Reproduction:
    """What a rerun gave: how many rows it compared and the first that differed (None: all equal)."""

    run_dir: Path
    steps: int
    total: int
    evals: int
    train_rows: int
    difference: str | None
    final_success: float | None
    warnings: list[str] = field(default_factory=list)
    kept_checkpoints: bool = False


def _cpu_warnings(provenance: dict) -> list[str]:
    """Where this machine's CPU is not the run's: the floats may then differ in the last digits."""
    recorded = provenance.get("cpu_signature")
    here = cpu_signature() if recorded else cpu_model()
    if (recorded or provenance.get("cpu")) != here:
        return [f"the run's CPU was {recorded or provenance.get('cpu')}, this one is {here}"]
    return []


def installed_versions() -> dict[str, str | None]:
    """This machine's versions of ``VERSIONED``, as a run records them (None: not installed)."""
    versions = {}
    for name in VERSIONED:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def version_difference(packages: dict | None) -> str | None:
    """The packages (of ``VERSIONED``) whose version the run recorded differs from this
    machine's, with both versions, as one clause; None where they agree or it recorded none."""
    mix = version_mix([packages, installed_versions()])
    if not mix:
        return None
    return (" and ".join(f"{name} {v[0]}" for name, v in mix.items()) + ", this machine has "
            + " and ".join(f"{name} {v[1]}" for name, v in mix.items()))


def _machine_warnings(provenance: dict) -> list[str]:
    """Where this machine is not the run's (CPU, package versions): its numbers may differ."""
    versions = version_difference(provenance.get("packages"))
    return _cpu_warnings(provenance) + ([f"the run was made with {versions}"] if versions else [])


def _base_checkpoint(info: dict, stored: dict, elsewhere: str | Path | None = None) -> str | None:
    """The run's base checkpoint (or a copy of it ``elsewhere``), checked to be the very weights
    it ran on."""
    base = info.get("base_policy") or {}
    path = elsewhere or base.get("checkpoint") or stored.get("base_checkpoint")
    if not path:
        return None
    if not Path(path).exists():
        raise BenchError(f"the run's base checkpoint {path} is not on this machine: put it there or name a copy "
                         "with --base-ckpt (a study's README says where its bases come from)")
    if base.get("sha256") and file_sha256(path) != base["sha256"]:
        raise BenchError(f"{path} is not the base the run used (sha256 {base['sha256'][:12]}...): "
                         "the same recipe retrained gives other weights")
    return path


def _train_rows(path: Path, upto: int) -> list[tuple]:
    if not path.exists():  # a run (or rerun) shorter than engine.log_every logs no row
        return []
    return [(r["env_step"], r["key"], r["value"]) for r in rundir.read_csv_rows(path, rundir.TRAIN_COLUMNS)
            if int(float(r["env_step"])) <= upto and r["key"] != "sps" and not r["key"].endswith("_seconds")]


def _eval_rows(path: Path, upto: int) -> list[dict]:
    return [{k: r.get(k) for k in EVAL_COMPARED} for r in rundir.read_csv_rows(path, rundir.EVAL_COLUMNS)
            if int(float(r["env_step"])) <= upto]


def _first_difference(stored: list, rerun: list, what: str) -> str | None:
    for old, new in zip(stored, rerun):
        if old != new:
            if isinstance(old, dict):
                keys = [k for k in old if old[k] != new[k]]
                return (f"evaluation at env step {old['env_step']}: "
                        + ", ".join(f"{k} {new[k]} (stored {old[k]})" for k in keys))
            return f"training log at env step {old[0]}: {old[1]} {new[2]} (stored {old[2]})" if old[:2] == new[:2] \
                else f"training log at env step {old[0]}: {new[1]} where the stored run logged {old[1]}"
    if len(stored) != len(rerun):
        return f"{what}: {len(rerun)} rows, the stored run {len(stored)}"
    return None


def reproduce(run_dir: Path, steps: int | None = None, keep_checkpoints: bool = False,
              base_checkpoint: str | Path | None = None, scratch: Path | None = None,
              progress: bool = True, warn=print) -> Reproduction:
    """Rerun the finished run in ``run_dir`` (its first ``steps`` env steps, or all) and compare;
    ``base_checkpoint``: a copy of its base at another path than the recorded one. Where the run
    was made with other package versions than this machine's, ``warn`` says so in one line
    first (a rerun may take hours)."""
    run_dir = Path(run_dir)
    state = rundir.inspect(run_dir)
    if state.status != "done":
        raise BenchError(f"{run_dir}: not a finished run ({state.status}); bench reproduce reruns finished runs")
    stored, info = state.config, state.info
    config = stored["config"]
    total = int(config["engine"]["total_steps"])
    steps = total if steps is None else steps
    if not 1 <= steps <= total:
        raise BenchError(f"--steps must be between 1 and the run's {total:,} env steps, got {steps}")
    if keep_checkpoints and steps != total:
        raise BenchError("--keep-checkpoints needs the whole run (its final checkpoint): leave out --steps")
    base_checkpoint = _base_checkpoint(info, stored, base_checkpoint)
    versions = version_difference((info.get("provenance") or {}).get("packages"))
    if versions:
        warn(f"bench reproduce: {run_dir} was made with {versions}; the comparison may differ for that alone",
             file=sys.stderr)
    plugins = [p["path"] if isinstance(p, dict) else p for p in info.get("plugins") or []]
    own_scratch = scratch is None
    scratch = Path(tempfile.mkdtemp(prefix="bench-reproduce-")) if own_scratch else Path(scratch)
    rerun_dir = scratch / "run"
    try:
        summary = train_online(config["task"], config["method_name"], base=config["base"] or "bet",
                               seed=int(config["seed"]), profile=info.get("profile", config["base_profile"]),
                               steps=steps, overrides=stored_overrides(config, skip=("engine.total_steps",)),
                               out=rerun_dir, base_checkpoint=str(base_checkpoint) if base_checkpoint else None,
                               demos=stored.get("demos"),
                               plugins=plugins, progress=progress)
        if summary["status"] != "done":
            raise BenchError(f"the rerun {summary['status']}: {summary.get('error')}")
        evals = _eval_rows(run_dir / rundir.EVALS, steps)
        train = _train_rows(run_dir / rundir.TRAIN, steps)
        rerun_evals = _eval_rows(rerun_dir / rundir.EVALS, steps)
        rerun_train = _train_rows(rerun_dir / rundir.TRAIN, steps)
        if steps < total:  # a shortened rerun ends with an evaluation and a log row the stored run has not there
            eval_grid, train_grid = {r["env_step"] for r in evals}, {r[0] for r in train}
            rerun_evals = [r for r in rerun_evals if r["env_step"] in eval_grid]
            rerun_train = [r for r in rerun_train if r[0] in train_grid]
        difference = (_first_difference(evals, rerun_evals, "evaluations")
                      or _first_difference(train, rerun_train, "training log"))
        result = Reproduction(run_dir, steps, total, len(evals), len(train), difference,
                              float(evals[-1]["success_once"]) if evals else None,
                              _cpu_warnings(info.get("provenance") or {}))  # versions: said above
        if keep_checkpoints and difference is None:
            result.kept_checkpoints = _keep(rerun_dir, run_dir)
        return result
    finally:
        if own_scratch:
            shutil.rmtree(scratch, ignore_errors=True)


def _keep(rerun_dir: Path, run_dir: Path) -> bool:
    """Copy the rerun's checkpoints into the stored run, whole under a temporary name and then
    renamed (False where it has its final checkpoint already)."""
    target = run_dir / rundir.CHECKPOINT.parent
    with rundir.RunLock(run_dir):
        if (run_dir / rundir.CHECKPOINT).exists():
            return False
        tmp = run_dir / ".checkpoints.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.rmtree(target, ignore_errors=True)  # a folder without the final checkpoint
        shutil.copytree(rerun_dir / rundir.CHECKPOINT.parent, tmp)
        tmp.replace(target)  # whole, or not at all
    return True


def render(result: Reproduction) -> str:
    head = str(result.run_dir) + (f" (its first {result.steps:,} env steps)" if result.steps < result.total else "")
    lines = [f"note: {w}; the numbers may differ in the last digits" for w in result.warnings]
    if result.difference:
        lines.append(f"{head}: the rerun differs, {result.difference}")
    else:
        lines.append(f"{head}: reproduced, {result.evals} evaluations and {result.train_rows} training-log rows "
                     f"equal to the stored run's (success {result.final_success:.2f} at the last)")
        if result.kept_checkpoints:
            lines.append(f"checkpoints kept in {result.run_dir / rundir.CHECKPOINT.parent}")
    return "\n".join(lines)

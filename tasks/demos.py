"""Demonstrations for a task: generated (ManiSkill), from Minari (Adroit) or from a file.

Generated datasets are cached under the data directory (``$BENCH_DATA``, default the user
cache dir) with a key naming everything that determines them, so repeating a request is
instant; a smaller request reuses a larger cached set with the same first seed, because
generation keeps the first successful seeds in order. An interrupted generation leaves its work in
``partial_<file>`` beside the entry, and the same request resumes from it.
"""

from __future__ import annotations

import importlib.metadata
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

from tasks.dataset import DemoDataset
from tasks.errors import BenchError
from tasks.registry import TaskSpec, get_task

CACHE_FORMAT = 1


def data_dir() -> Path:
    """Root of generated data: ``$BENCH_DATA`` or the platform's user cache dir."""
    if os.environ.get("BENCH_DATA"):
        return Path(os.environ["BENCH_DATA"]).expanduser()
    import platformdirs

    return Path(platformdirs.user_cache_dir("bench"))


@dataclass
class DemoResult:
    """A dataset, where it is stored, and how it was obtained."""

    dataset: DemoDataset
    path: Path
    cached: bool
    report: dict = field(default_factory=dict)

    def summary(self) -> dict:
        return {"path": str(self.path), "cached": self.cached, **self.dataset.summary(), **self.report}


def generated_demo_path(spec: TaskSpec, num: int, seed: int, out: Path | None = None) -> Path:
    version = importlib.metadata.version("mani-skill")
    folder = out or data_dir() / "demos" / spec.suite / spec.name
    return folder / f"mp_{spec.control_mode}_ms{version}_f{CACHE_FORMAT}_seed{seed}_n{num}.npz"


def _cached_superset(path: Path, num: int) -> Path | None:
    """A cached file of the same request with at least ``num`` demos, if any."""
    if path.exists():
        return path
    stem = re.sub(r"_n\d+$", "", path.stem)
    best = None
    for candidate in path.parent.glob(f"{stem}_n*.npz"):
        n = int(candidate.stem.rsplit("_n", 1)[1])
        if n >= num and (best is None or n < best[0]):
            best = (n, candidate)
    return best[1] if best else None


def obtain(task: str | TaskSpec, num: int | None = None, from_path: str | os.PathLike | None = None,
           minari_id: str | None = None, out: str | os.PathLike | None = None,
           workers: int | None = None, seed: int = 0, progress: bool = True,
           force: bool = False, file_hint: str = "--from PATH") -> DemoResult:
    """Get demonstrations for a task from the first source given: file, Minari, the task default.

    Args:
        task: registry id or spec.
        num: how many demos to generate (generated sources only).
        from_path: a local ``.npz``/``.h5``/``.hdf5`` file.
        minari_id: a Minari dataset id (default for Adroit: the task's D4RL human demos).
        out: folder for generated datasets instead of the cache.
        workers: parallel generation processes (default: all cores).
        seed: first seed tried by the generator.
        progress: show a progress bar when attached to a terminal.
        force: regenerate even if cached.
        file_hint: how the command in use takes a demonstration file, named in error messages
            (``bench demos``: "--from PATH", ``bench train``/``train-base``: "--demos PATH",
            ``bench run``: "--demos TASK=PATH").
    """
    spec = get_task(task) if isinstance(task, str) else task
    if from_path is not None:
        dataset = DemoDataset.load(from_path).validate_for(spec, str(from_path))
        return DemoResult(dataset, Path(from_path), cached=True)
    if minari_id is not None or spec.demo_source == "minari":
        from tasks import minari_demos

        dataset_id = minari_id or spec.minari_id
        dataset, path = minari_demos.load(dataset_id, file_hint=file_hint)
        return DemoResult(dataset.validate_for(spec, f"Minari dataset {dataset_id!r}"), path, cached=True)
    if spec.unavailable_reason:  # no env at all here, so a file would not help either
        raise BenchError(f"task {spec.id} is unavailable: {spec.unavailable_reason}")
    if spec.demo_source != "motion_planning":
        why = f" (ManiSkill3 ships no motion-planning solution for {spec.env_id})" \
            if spec.suite == "maniskill" else ""
        raise BenchError(f"{spec.id} has no demonstration generator here{why}; "
                         f"pass a demonstration file with {file_hint}")
    if num is None or num < 1:
        raise BenchError(f"--num must be a positive number of demos, got {num}")
    return _generate_cached(spec, num, seed, Path(out) if out else None, workers, progress, force, file_hint)


def _generate_cached(spec: TaskSpec, num: int, seed: int, out: Path | None, workers: int | None,
                     progress: bool, force: bool, file_hint: str) -> DemoResult:
    from tasks import maniskill_demos

    path = generated_demo_path(spec, num, seed, out)
    hit = None if force else _cached_superset(path, num)
    if hit is not None:
        try:
            dataset = DemoDataset.load(hit)
        except BenchError:
            hit = None  # an unreadable cache entry is regenerated, not trusted
        else:
            dataset.validate_for(spec, str(hit))
            if dataset.num_episodes > num:  # the same first seeds: write the smaller set too
                meta = {k: v for k, v in dataset.meta.items() if k not in ("attempts", "failed", "seconds")}
                dataset = DemoDataset(dataset.episodes[:num], dict(meta, subset_of=hit.name))
                hit = dataset.save(path)
            return DemoResult(dataset, hit, cached=True, report=_report_of(dataset.meta))
    spec.require_available()
    partial = partial_demo_path(path)
    if force:
        partial.unlink(missing_ok=True)
    dataset, report = maniskill_demos.generate(spec, num, seed=seed, workers=workers, progress=progress,
                                               file_hint=file_hint, partial=partial)
    dataset.validate_for(spec, "generated demos")
    dataset.save(path)
    partial.unlink(missing_ok=True)
    return DemoResult(dataset, path, cached=False, report=report)


def partial_demo_path(path: Path) -> Path:
    """Where an interrupted generation of ``path`` keeps its work (not matched as a cached set)."""
    return path.with_name(f"partial_{path.name}")


def _report_of(meta: dict) -> dict:
    return {k: meta[k] for k in ("attempts", "failed", "seconds") if k in meta}

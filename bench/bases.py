"""The base-policy store: where trained base policies live and how they are found again.

    $BENCH_DATA/base/<suite>/<Task>/<arch>/<key>/
        config.json          task, resolved training config, dataset summary
        evals.csv            one row per selection evaluation (step, success, checkpoint)
        train_log.csv        loss and learning rate every 100 steps
        checkpoints/stepN.pt every evaluated checkpoint (to pick a deliberately weak one)
        best.pt              the first checkpoint with the best selection success
        result.json          written last: best and final success, evaluations

A run is trained in ``<key>.partial``, which also holds ``resume.pt`` (weights, optimizer,
schedule, RNG and selection state, every ``methods.base.train.RESUME_EVERY`` steps): a trainer
killed at any moment goes on from there when the same command runs again, to the weights an
uninterrupted run ends with. A partial run carried from another machine (its directory copied,
a few MB) is taken up with ``train_base(..., resume_from=DIR)`` (``bench train-base --resume-from``).

``key`` hashes the task, the demonstrations and the training config, so the same request
returns the stored run instead of training again. A run is trained in ``<key>.partial`` and
renamed when complete, so a killed training never leaves a run that looks finished. One process
trains a key at a time: it holds ``<key>.lock`` (flock, dropped by the kernel when the process
dies); a second process asking for the same key says so and waits, then finds the stored run.
A ``.partial`` left by a killed trainer is resumed by the next one under the lock, or removed
when it has no resume state yet.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shutil
import sys
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from bench.rundir import atomic_save, atomic_write, csv_text, read_json, write_json
from methods.base.frozen import checkpoint_payload
from methods.base.train import BaseTrainConfig, fit, resolve_config
from methods.config import to_dict
from tasks.dataset import DemoDataset
from tasks.demos import DemoResult
from tasks.errors import BenchError
from tasks.registry import TaskSpec

QUICK_NUM_DEMOS = 100  # generated ManiSkill demos used by the quick profile by default
RESULT, BEST, RESUME = "result.json", "best.pt", "resume.pt"


@dataclass
class BaseTrainResult:
    checkpoint: Path
    run_dir: Path
    best_eval_success: float
    best_step: int
    final_success: float
    final_episodes: int
    steps: int
    wall_time: float
    cached: bool
    evals: list[dict]

    def summary(self) -> dict:
        return {"checkpoint": str(self.checkpoint), "run_dir": str(self.run_dir),
                "best_eval_success": self.best_eval_success, "best_step": self.best_step,
                "final_success": self.final_success, "eval_episodes": self.final_episodes,
                "steps": self.steps, "wall_time": round(self.wall_time, 1), "cached": self.cached}


class BaseRunFiles:
    """The sink ``methods.base.train.fit`` writes a base run through."""

    def __init__(self, run_dir: Path):
        self.run_dir = Path(run_dir)

    def save_checkpoint(self, step: int, model, stats, task_id: str, metrics: dict, rollout_mode: str = "eval") -> str:
        path = self.run_dir / "checkpoints" / f"step{step}.pt"
        atomic_save(checkpoint_payload(model, stats, task_id, extra={"step": step, **metrics},
                                       rollout_mode=rollout_mode), path)
        return path.name

    def set_best(self, name: str) -> None:
        atomic_write(self.run_dir / BEST, (self.run_dir / "checkpoints" / name).read_bytes())

    def write_logs(self, log_rows: list[dict], evals: list[dict]) -> None:
        for name, rows in (("train_log.csv", log_rows), ("evals.csv", evals)):
            if rows:
                atomic_write(self.run_dir / name, csv_text(rows))

    def save_resume(self, state: dict) -> None:
        atomic_save(state, self.run_dir / RESUME)

    def load_resume(self) -> dict | None:
        path = self.run_dir / RESUME
        return torch.load(path, weights_only=True) if path.exists() else None


def dataset_fingerprint(dataset: DemoDataset) -> str:
    h = hashlib.sha256()
    for e in dataset.episodes:
        h.update(np.ascontiguousarray(e.observations).tobytes())
        h.update(np.ascontiguousarray(e.actions).tobytes())
    return h.hexdigest()[:16]


# Options added after bases were cached: at these defaults they leave a base's key as it was.
LATER_OPTIONS = {("eval", "rollout_mode"): "eval", ("optim", "obs_noise"): 0.0, ("optim", "obs_std_floor"): 0.0,
                 ("optim", "obs_zscore"): True,
                 ("model", "tanh_head"): False, ("model", "action_scale"): 1.0}


def run_key(spec: TaskSpec, config: BaseTrainConfig, fingerprint: str) -> str:
    config_dict = to_dict(config)
    if config_dict.get("vision", None) is None:  # a state base: its key as before image bases
        config_dict.pop("vision", None)
    for (section, name), default in LATER_OPTIONS.items():
        if config_dict[section].get(name, default) == default:  # absent: an architecture without it
            config_dict[section].pop(name, None)
    payload = json.dumps({"task": spec.id, "data": fingerprint, "config": config_dict}, sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()[:12]


def train_base(spec: TaskSpec, dataset: DemoDataset, config: BaseTrainConfig, root: Path,
               force: bool = False, progress: bool = True, resume_from: Path | None = None) -> BaseTrainResult:
    """Train (or fetch from ``root``) a base policy; ``resume_from``: a partial run of the same key
    copied from elsewhere (its ``<key>.partial`` directory), taken up instead of starting over."""
    if config.num_demos is not None and config.vision is None:  # image demos are cut before rendering
        if config.num_demos > dataset.num_episodes:
            raise BenchError(f"num_demos={config.num_demos} but the dataset has {dataset.num_episodes} episodes")
        dataset = DemoDataset(dataset.episodes[:config.num_demos], dataset.meta)
    dataset.validate_for(spec, "demonstrations")
    key = run_key(spec, config, dataset_fingerprint(dataset))
    run_dir = root / spec.suite / spec.name / config.arch / key
    if resume_from is not None:
        _check_carried(Path(resume_from), key)
    if (run_dir / RESULT).exists() and not force:
        return _result_from(run_dir, cached=True)
    with key_lock(run_dir) as waited:
        if (run_dir / RESULT).exists() and (waited or not force):  # trained meanwhile by the holder
            return _result_from(run_dir, cached=True)
        if run_dir.exists():
            shutil.rmtree(run_dir)  # a forced run starts over
        partial = run_dir.with_name(run_dir.name + ".partial")
        if resume_from is not None and Path(resume_from).resolve() != partial.resolve():
            shutil.rmtree(partial, ignore_errors=True)
            shutil.copytree(resume_from, partial)
        elif force or not (partial / RESUME).exists():
            shutil.rmtree(partial, ignore_errors=True)  # a killed trainer's; nobody else writes it (the lock)
        if not (partial / RESUME).exists():
            meta = json.loads(json.dumps(dataset.meta, default=str))
            write_json(partial / "config.json", {"task": spec.id, "key": key, "config": to_dict(config),
                                                 "dataset": {**dataset.summary(), **meta}})
        if progress:
            print(f"bench: training base {key} in {partial} (resumable: the same command goes on after a kill)",
                  file=sys.stderr, flush=True)
        result = fit(spec, dataset, config, BaseRunFiles(partial), progress)
        write_json(partial / RESULT, result)
        (partial / RESUME).unlink(missing_ok=True)  # optimizer state: only a partial run needs it
        os.replace(partial, run_dir)
    return _result_from(run_dir, cached=False)


def _check_carried(carried: Path, key: str) -> None:
    """A carried partial run must be this request's: the same task, demos and config."""
    if not (carried / RESUME).exists() or not (carried / "config.json").exists():
        raise BenchError(f"--resume-from {carried}: not a partial base run (it needs config.json and {RESUME})")
    carried_key = read_json(carried / "config.json").get("key")
    if carried_key != key:
        raise BenchError(f"--resume-from {carried}: a partial run of base {carried_key}, but this command trains "
                         f"base {key} (another task, demos or config); give the command that started it")


@contextmanager
def key_lock(run_dir: Path):
    """Hold ``<key>.lock`` for the block; yields whether another process held it first (then this
    one waited for it, saying so on stderr)."""
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    with open(run_dir.with_name(run_dir.name + ".lock"), "a") as f:
        waited = False
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            waited = True
            print(f"bench: another process is training base {run_dir.name} ({run_dir.parent}); waiting for it",
                  file=sys.stderr, flush=True)
            fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield waited
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def obtain_base(task: str, arch: str, profile: str = "quick", overrides: list[str] | None = None,
                seed: int = 0, demos_path: str | None = None, minari_id: str | None = None,
                num_demos: int | None = None, force: bool = False, progress: bool = True,
                file_hint: str = "--demos PATH", obs_mode: str = "state",
                resume_from: str | None = None) -> tuple[BaseTrainResult, DemoResult]:
    """A trained base policy for ``task``: from the store, or trained now. Online runs use this.

    Args:
        task: registry id.
        arch: ``bet``, ``diffusion``, ``mlp``, ``rnn`` or ``cnn``.
        profile: ``quick`` or ``paper`` training settings.
        overrides: ``key=value`` config overrides.
        seed: training seed.
        demos_path / minari_id: demonstrations from a file or Minari instead of the task default.
        num_demos: demos to use (generated: how many to generate; files: the first N).
        force: retrain even if stored.
        progress: progress bars on a terminal.
        file_hint: how the calling command takes a demonstration file (for error messages).
        obs_mode: ``rgb`` trains an image base on the demos re-rendered (``tasks.image_demos``,
            cached; demos whose replay leaves their record are left out, and said so).
        resume_from: a partial run of this base copied from another machine, to go on from.
    """
    from tasks.demos import data_dir
    from tasks.registry import get_task

    spec = get_task(task)
    if obs_mode not in spec.obs_modes:
        raise BenchError(f"{spec.id}: --obs-mode {obs_mode} is not available; choose {', '.join(spec.obs_modes)}")
    config = resolve_config(arch, spec, profile, overrides or [], seed, obs_mode)  # validate before any work
    demos = task_demos(spec, profile, demos_path, minari_id, num_demos, progress, file_hint)
    if not _generated(spec, demos_path, minari_id) and num_demos:
        config = replace(config, num_demos=num_demos)  # the first N of the file, in the key
    dataset = demos.dataset if obs_mode == "state" else rendered_demos(spec, demos.dataset, config.num_demos)
    result = train_base(spec, dataset, config, data_dir() / "base", force=force, progress=progress,
                        resume_from=None if resume_from is None else Path(resume_from))
    return result, demos


REPLAY_SEEDS = range(0, 20000)  # the resets searched for a demo's first observation (``bench demos``'s default)


def rendered_demos(spec: TaskSpec, dataset: DemoDataset, num_demos: int | None = None) -> DemoDataset:
    """The first ``num_demos`` demos as image demos (rendered once, then cached), diverging replays left out."""
    from tasks.demos import data_dir
    from tasks.image_demos import image_demos, load_images

    if num_demos is not None:
        dataset = DemoDataset(dataset.episodes[:num_demos], dataset.meta)
    path = image_demos(spec, dataset, REPLAY_SEEDS, data_dir() / "image_demos", drop_diverging=True)
    rendered = load_images(path)
    dropped = rendered.meta.get("dropped", [])
    if dropped:
        print(f"bench: {len(dropped)} of {dataset.num_episodes} demos left out of the image demos (their replay "
              f"leaves the record; {path})", file=sys.stderr)
    return rendered


def _generated(spec: TaskSpec, demos_path, minari_id) -> bool:
    return demos_path is None and minari_id is None and spec.demo_source == "motion_planning"


def task_demos(spec: TaskSpec, profile: str = "quick", demos_path: str | None = None, minari_id: str | None = None,
               num_demos: int | None = None, progress: bool = True, file_hint: str = "--demos PATH") -> DemoResult:
    """The demonstrations a base is trained on (and methods that learn from demos read): a file,
    Minari, or the task's generated demos (``num_demos`` of them, by default 100 for the quick
    profile and the paper's count for the paper profile). ``num_demos`` does not cut a file here."""
    from tasks.demos import obtain

    if _generated(spec, demos_path, minari_id):
        num = num_demos or (spec.paper_num_demos if profile == "paper" else QUICK_NUM_DEMOS)
        return obtain(spec, num=num, progress=progress, file_hint=file_hint)
    return obtain(spec, from_path=demos_path, minari_id=minari_id, file_hint=file_hint)


def _result_from(run_dir: Path, cached: bool) -> BaseTrainResult:
    r = read_json(run_dir / RESULT)
    return BaseTrainResult(checkpoint=run_dir / BEST, run_dir=run_dir, cached=cached,
                           best_eval_success=r["best_eval_success"], best_step=r["best_step"],
                           final_success=r["final_success"], final_episodes=r["final_episodes"],
                           steps=r["steps"], wall_time=r["wall_time"], evals=r["evals"])


def checkpoint_near(run_dir: Path, target_success: float) -> tuple[Path, dict]:
    """The evaluated checkpoint whose selection success is closest to ``target_success``.

    The paper also refines a deliberately weak base; every evaluated checkpoint is kept for this.
    """
    evals = read_json(Path(run_dir) / RESULT)["evals"]
    best = min(evals, key=lambda e: (abs(e["success_once"] - target_success), e["step"]))
    return Path(run_dir) / "checkpoints" / best["checkpoint"], best

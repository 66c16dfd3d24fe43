"""One online run (``bench train``): resolve its config, get its base policy, run the engine
into a run directory, and keep that directory consistent whatever happens.

Run directory::

    config.json   the fully resolved config (engine, SAC, method options, base checkpoint)
    run.json      identity, provenance (git commit, dirty tree, package versions, host), status
                  (running | done | failed | interrupted), error, resume count, times, summary
    eval.csv      one row per evaluation          train.csv  long format: env_step, key, value
    checkpoints/last.pt                            DONE       written last, when finished

A directory with DONE is not rerun; one with a checkpoint resumes; the same command always
continues the same run (a different config in the same directory is refused).
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.metadata
import json
import os
import platform
import socket
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from methods.config import apply_overrides, to_dict
from methods.engine import Diverged, Engine, EngineConfig, atomic_write
from methods.method import MethodContext, get_method, load_plugin
from methods.sac import SACConfig
from tasks.errors import BenchError
from tasks.registry import get_task

PROFILES = ("quick", "paper")
BASE_ARCHS = ("bet", "diffusion", "mlp", "rnn", "cnn")
PACKAGES = ("torch", "numpy", "gymnasium", "gymnasium-robotics", "mujoco", "mani-skill", "sapien",
            "stable-baselines3", "bench")


@dataclass
class RunConfig:
    """Everything that defines a run (``--set`` reaches every field: ``sac.batch_size=256``,
    ``method.alpha=0.1``, ``engine.eval_every=5000``)."""

    task: str
    method_name: str
    base: str | None
    base_profile: str
    seed: int
    engine: EngineConfig = field(default_factory=EngineConfig)
    sac: SACConfig = field(default_factory=SACConfig)
    method: object = None


def default_engine(profile: str, chunked: bool) -> EngineConfig:
    if profile == "paper":  # official code notes 1.7: 3M (BeT) / 4M (DP) steps, 16 envs, 50 x 50k evals
        return EngineConfig(total_steps=4_000_000 if chunked else 3_000_000, num_envs=16, eval_every=50_000,
                            eval_episodes=50, eval_envs=5, checkpoint_every=100_000, log_every=20_000)
    return EngineConfig()  # quick: 100k steps, 4 envs, 50 episodes every 10k


def default_sac(profile: str) -> SACConfig:
    if profile == "paper":
        return SACConfig()
    # quick: batch 256 for CPU cost; entropy coefficient from 0.01, because its Adam step moves
    # log(coef) by ~lr per update: over the ~10^4 updates of a CPU run a start at 1.0 stays near
    # 1.0 and the entropy bonus swamps the {-1, 0} rewards (measured on Door: mean Q +552).
    return SACConfig(batch_size=256, init_entropy_coef=0.01)


def resolve(task: str, method: str, base: str | None = "bet", seed: int = 0, profile: str = "quick",
            steps: int | None = None, overrides: list[str] | None = None) -> RunConfig:
    """Validate everything the user gave before any work starts."""
    spec = get_task(task)
    if profile not in PROFILES:
        raise BenchError(f"unknown profile {profile!r}. Valid: {', '.join(PROFILES)}")
    cls = get_method(method)
    if cls.uses_base:
        if base not in BASE_ARCHS:
            raise BenchError(f"unknown base {base!r}. Valid: {', '.join(BASE_ARCHS)}")
    else:
        base = None
    engine = default_engine(profile, base == "diffusion")
    if steps is not None:
        if steps < 1:
            raise BenchError(f"--steps must be >= 1, got {steps}")
        engine = dataclasses.replace(engine, total_steps=steps)
    config = RunConfig(task=spec.id, method_name=method, base=base, base_profile=profile, seed=seed,
                       engine=engine, sac=default_sac(profile), method=cls.Config())
    config = apply_overrides(config, overrides or [])
    for fixed in ("task", "method_name", "base", "seed"):
        if getattr(config, fixed) != {"task": spec.id, "method_name": method, "base": base, "seed": seed}[fixed]:
            raise BenchError(f"--set {fixed}: use the command's own option instead")
    return config


def default_run_dir(config: RunConfig, overrides: list[str] | None, root: str | Path = "results/train") -> Path:
    variant = config.base or "nobase"
    if overrides:
        variant += "-" + hashlib.sha1(json.dumps(sorted(overrides)).encode()).hexdigest()[:8]
    return Path(root) / config.task / config.method_name / variant / f"seed={config.seed}"


def git_state(root: Path) -> dict:
    """Commit, dirty flag and hash of the uncommitted diff of the code at ``root``."""
    def git(*args):
        try:
            return subprocess.run(["git", *args], cwd=root, capture_output=True, text=True, timeout=10).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""

    status = git("status", "--porcelain", "--untracked-files=no")
    return {"git_commit": git("rev-parse", "HEAD") or None, "git_dirty": bool(status),
            "git_diff_sha1": hashlib.sha1(git("diff", "HEAD").encode()).hexdigest() if status else None}


SNAPSHOT_FILE = "snapshot.json"  # in a code snapshot (SLURM jobs): the git state at submission


def provenance(seed: int) -> dict:
    root = Path(__file__).resolve().parents[1]
    snapshot = root / SNAPSHOT_FILE
    code = ({**json.loads(snapshot.read_text()), "code_snapshot": str(root)} if snapshot.exists()
            else git_state(root))
    versions = {}
    for name in PACKAGES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    slurm = {k.lower(): os.environ[k] for k in ("SLURM_JOB_ID", "SLURM_ARRAY_JOB_ID", "SLURM_ARRAY_TASK_ID")
             if k in os.environ}
    return {**code, "packages": versions, "python": platform.python_version(), "host": socket.gethostname(),
            "platform": platform.platform(), "torch_threads": torch.get_num_threads(), "seed": seed, **slurm}


def train_online(task: str, method: str, base: str | None = "bet", seed: int = 0, profile: str = "quick",
                 steps: int | None = None, overrides: list[str] | None = None, out: str | Path | None = None,
                 base_checkpoint: str | Path | None = None, demos: str | None = None,
                 plugins: list[str] | None = None, force: bool = False, progress: bool = True) -> dict:
    """Run (or resume, or skip if done) one online run; returns its summary."""
    for path in plugins or []:
        load_plugin(path)
    config = resolve(task, method, base, seed, profile, steps, overrides)
    run_dir = Path(out) if out else default_run_dir(config, overrides)
    config_dict = {"config": to_dict(config), "base_checkpoint": str(base_checkpoint) if base_checkpoint else None,
                   "demos": demos}
    if force and run_dir.exists():
        import shutil

        shutil.rmtree(run_dir)
    stored = run_dir / "config.json"
    if stored.exists():
        previous = json.loads(stored.read_text())
        if previous.get("config") != config_dict["config"]:
            raise BenchError(f"{run_dir} holds a run with a different config; use another --out or --force")
        if (run_dir / "DONE").exists():
            info = json.loads((run_dir / "run.json").read_text())
            return {**info.get("summary", {}), "run_dir": str(run_dir), "status": "done", "skipped": True}
    spec = get_task(config.task)
    cls = get_method(config.method_name)

    make_base, chunk, base_info = None, 1, {}
    if cls.uses_base:
        make_base, chunk, base_info = _base_factory(spec, config, base_checkpoint, demos, progress)
        config_dict["base_checkpoint"] = base_info["checkpoint"]
    run_dir.mkdir(parents=True, exist_ok=True)
    if not stored.exists():
        atomic_write(stored, json.dumps(config_dict, indent=2))
    info_path = run_dir / "run.json"
    info = json.loads(info_path.read_text()) if info_path.exists() else {
        "task": config.task, "method": config.method_name, "base": config.base, "seed": seed, "profile": profile,
        "resumes": -1, "created": time.strftime("%Y-%m-%dT%H:%M:%S")}
    info.update(status="running", pid=os.getpid(), resumes=info["resumes"] + 1, provenance=provenance(seed),
                base_policy=base_info, started=time.strftime("%Y-%m-%dT%H:%M:%S"), error=None)
    atomic_write(info_path, json.dumps(info, indent=2))

    status, error, summary, engine = "failed", None, {}, None
    try:
        engine = build_engine(config, run_dir, make_base, chunk, progress)
        info["method_resolved"] = getattr(engine.method, "resolved", dict)()
        summary = engine.run()
        status = "done"
    except Diverged as exc:
        error = str(exc)
    except KeyboardInterrupt:
        status, error = "interrupted", "interrupted"
        raise
    except Exception as exc:
        error = f"{type(exc).__name__}: {exc}"
        raise
    finally:
        info.update(status=status, error=error, finished=time.strftime("%Y-%m-%dT%H:%M:%S"))
        if summary:
            info["summary"] = summary
        atomic_write(info_path, json.dumps(info, indent=2))
        if engine is not None:
            engine.close()
    if status == "done":
        atomic_write(run_dir / "DONE", time.strftime("%Y-%m-%dT%H:%M:%S") + "\n")
    return {**summary, "run_dir": str(run_dir), "status": status, "error": error}


def build_engine(config: RunConfig, run_dir: Path, make_base=None, chunk: int = 1, progress: bool = True) -> Engine:
    """The engine for ``config``, with its envs and method built (seeded from the config)."""
    from tasks.envs import make_vec_env

    spec, cls = get_task(config.task), get_method(config.method_name)
    torch.manual_seed(config.seed)
    ctx = MethodContext(spec=spec, num_envs=config.engine.num_envs, eval_envs=config.engine.eval_envs,
                        make_base=make_base, base_arch=config.base, chunk=chunk, seed=config.seed,
                        generator=torch.Generator().manual_seed(config.seed + 2))
    eval_env = make_vec_env(spec, config.engine.eval_envs, config.seed + 1)
    train_env = make_vec_env(spec, config.engine.num_envs, config.seed) if cls.learns else eval_env
    try:
        method = cls(config.method, ctx)
        return Engine(config.engine, config.sac, method, train_env, eval_env, run_dir, config.seed,
                      progress=progress, label=f"{config.task} {config.method_name} seed={config.seed}")
    except BaseException:
        for env in {id(train_env): train_env, id(eval_env): eval_env}.values():
            env.close()
        raise


def _base_factory(spec, config: RunConfig, checkpoint, demos, progress):
    if checkpoint is None:
        from methods.base.train import obtain_base

        result, _ = obtain_base(spec.id, config.base, config.base_profile, seed=0, demos_path=demos,
                                progress=progress)
        checkpoint, info = result.checkpoint, {"offline_success": result.final_success,
                                               "offline_episodes": result.final_episodes}
    else:
        info = {}
    make_base, chunk, loaded = load_base(spec, config.base, checkpoint)
    return make_base, chunk, {**loaded, **info}


def load_base(spec, arch: str, checkpoint):
    """(make_base(num_envs, seed), chunk, info) for a base checkpoint of ``spec``."""
    from methods.base.frozen import FrozenPolicy, load_model

    model, stats, payload = load_model(checkpoint, spec.id)
    if payload["arch"] != arch:
        raise BenchError(f"base checkpoint {checkpoint} is a {payload['arch']}, not --base {arch}")
    if (model.obs_dim, model.act_dim) != (spec.obs_dim, spec.act_dim):
        raise BenchError(f"base checkpoint {checkpoint} has dims {(model.obs_dim, model.act_dim)}, "
                         f"the task {(spec.obs_dim, spec.act_dim)}")

    def make_base(num_envs: int, seed: int) -> FrozenPolicy:
        return FrozenPolicy(model, stats, num_envs, seed=seed, task_id=spec.id)

    return make_base, model.act_horizon, {"checkpoint": str(checkpoint), "arch": payload["arch"]}

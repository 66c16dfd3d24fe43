"""One online run (``bench train``): resolve its config, own its run directory, get its base
policy, run the engine, and keep the directory consistent whatever happens.

The same command always continues the same run: a done run is skipped, a killed one resumes
from its last checkpoint, a done one asked for more steps is extended from its last checkpoint,
a damaged one is repaired from its checkpoint (or started over), a different config in the same
directory is refused, and a directory another live process writes is refused.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import importlib.metadata
import json
import os
import platform
import shutil
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from bench import rundir
from methods.config import apply_overrides, to_dict
from methods.engine import Diverged, Engine, EngineConfig
from methods.method import MethodContext, get_method, load_plugin, refusal
from methods.ppo import PPOConfig
from methods.sac import SACConfig
from tasks.errors import BenchError, unknown_choice
from tasks.registry import get_task

OBS_MODES = ("state", "rgb")
RL_ENCODERS = ("frozen", "drq", "drq_base")

PACKAGES = ("torch", "numpy", "gymnasium", "gymnasium-robotics", "mujoco", "mani-skill", "sapien",
            "stable-baselines3", "peft", "bench")

# Profiles are overrides on the dataclass defaults, which are the paper's (tab:shared_hp and the
# official code's defaults). Each quick value says why it differs.
PROFILES: dict[str, tuple[str, ...]] = {
    "paper": (),
    "quick": (
        "engine.total_steps=100000",  # minutes to hours on a laptop CPU, not days
        "engine.num_envs=4", "engine.eval_envs=4",  # 2-8 cores
        "engine.eval_every=10000", "engine.checkpoint_every=10000", "engine.log_every=2000",
        "sac.batch_size=256",  # an update at 1024 costs ~80 ms on 2 cores
        # the coefficient's Adam step moves log(coef) by ~lr per update: over a CPU run's ~1e4
        # updates a start at 1.0 stays near 1.0 and the entropy bonus swamps the {-1, 0} rewards
        "sac.init_entropy_coef=0.01",
    ),
}
PAPER_STEPS, PAPER_STEPS_CHUNKED = 3_000_000, 4_000_000  # official code notes 1.7 (BeT / DP)


@dataclass
class RunConfig:
    """Everything that defines a run (``--set`` reaches every section: ``sac.batch_size=256``,
    ``method.alpha=0.1``, ``engine.eval_every=5000``, ``base_rollout=dropout``).

    Args:
        base_rollout: how the frozen base acts: ``eval`` (network in eval mode), ``dropout``
            (BeT with dropout kept on, as the official code runs it), None: the mode its checkpoint prefers.
        backbone: the RL core, ``sac`` or ``ppo`` (``methods.ppo``, settings in ``ppo``; its
            discount is ``sac.gamma``).
        obs_mode: ``state``, or ``rgb``: the envs render, an image base's frozen encoder turns each
            frame (with the robot's joints) into the embedding every network and buffer sees.
        rl_encoder: with ``obs_mode=rgb``, what the actor and critics see: ``frozen``, the base's
            frozen embedding (the authors' setting, an embedding replay buffer); ``drq``, their own
            image encoder (the base encoder's architecture, fresh weights) trained by the critic
            loss on randomly shifted frames from an image replay buffer (uint8), the actor reading
            its features detached, as DrQ-v2; ``drq_base``, the same starting from the base
            encoder's weights.
    """

    task: str
    method_name: str
    base: str | None
    base_profile: str
    seed: int
    base_rollout: str | None = None
    backbone: str = "sac"
    obs_mode: str = "state"
    rl_encoder: str = "frozen"
    engine: EngineConfig = field(default_factory=EngineConfig)
    sac: SACConfig = field(default_factory=SACConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    method: object = None


def base_archs() -> list[str]:
    from methods.base.models import ARCHITECTURES

    return list(ARCHITECTURES)


def stored_overrides(config: dict, skip: tuple[str, ...] = ()) -> list[str]:
    """``--set`` strings that resolve a run's stored config (config.json's ``config``) again,
    leaving out the keys in ``skip`` (e.g. ``engine.total_steps``)."""
    out = []
    for section in ("engine", "sac", "ppo", "method"):
        for key, value in (config.get(section) or {}).items():
            if f"{section}.{key}" in skip:
                continue
            text = json.dumps(value) if isinstance(value, (list, dict)) else "null" if value is None else str(value)
            out.append(f"{section}.{key}={text}")
    for key in ("backbone", "base_rollout", "obs_mode", "rl_encoder"):
        if config.get(key) is not None and key not in skip:
            out.append(f"{key}={config[key]}")
    return out


def resolve(task: str, method: str, base: str | None = "bet", seed: int = 0, profile: str = "quick",
            steps: int | None = None, overrides: list[str] | None = None) -> RunConfig:
    """The run's config: defaults, then the profile, then the method's ``run_defaults``, then
    ``--steps``, then ``--set``; all validated before any work starts."""
    spec = get_task(task)
    available, reason = spec.availability()
    if not available:
        raise BenchError(f"task {spec.id} is unavailable here: {reason}")
    if profile not in PROFILES:
        raise BenchError(f"unknown profile {profile!r}. Valid: {', '.join(PROFILES)}")
    cls = get_method(method)
    if cls.uses_base:
        if base not in base_archs():
            raise BenchError(f"unknown base {base!r}. Valid: {', '.join(base_archs())}")
        if cls.refuses_base(base):
            raise BenchError(cls.refuses_base(base))
    else:
        base = None
    if steps is not None and steps < 1:
        raise BenchError(f"--steps must be >= 1, got {steps}")
    config = RunConfig(task=spec.id, method_name=method, base=base, base_profile=profile, seed=seed,
                       method=cls.Config())
    config = apply_overrides(config, list(PROFILES[profile]) + list(cls.run_defaults)
                             + ([f"engine.total_steps={steps}"] if steps else []) + list(overrides or []))
    if config.engine.total_steps is None:
        total = PAPER_STEPS_CHUNKED if base == "diffusion" else PAPER_STEPS
        config = dataclasses.replace(config, engine=dataclasses.replace(config.engine, total_steps=total))
    if config.obs_mode not in OBS_MODES:
        raise unknown_choice("obs_mode", config.obs_mode, OBS_MODES)
    if config.obs_mode not in spec.obs_modes:
        raise BenchError(f"{spec.id}: obs_mode {config.obs_mode} is not available; choose {', '.join(spec.obs_modes)}")
    if config.rl_encoder not in RL_ENCODERS:
        raise unknown_choice("rl_encoder", config.rl_encoder, RL_ENCODERS)
    if config.rl_encoder != "frozen" and (config.obs_mode != "rgb" or config.backbone != "sac"):
        raise BenchError(f"rl_encoder={config.rl_encoder} trains an image encoder in the SAC update: it needs "
                         f"obs_mode=rgb and backbone=sac (this run: {config.obs_mode}, {config.backbone})")
    if refusal(cls, base, config.backbone, config.obs_mode):
        raise BenchError(refusal(cls, base, config.backbone, config.obs_mode))
    if config.backbone == "ppo" and (config.sac.n_step > 1 or cls.relabels_episodes or config.method is not None
                                     and getattr(config.method, "offline_ratio", 0)):
        raise BenchError(f"{method} with backbone=ppo: PPO learns on-policy from its own rollouts "
                         "(no n-step rows, relabelled episodes or demo batches)")
    if config.engine.eval_worker_refusal():
        raise BenchError(config.engine.eval_worker_refusal())
    if config.engine.eval_worker and cls.evaluation_steers_training:
        raise BenchError(f"engine.eval_worker=True: {method}'s evaluations steer its training, so they cannot "
                         "run beside it (leave engine.eval_worker off)")
    if config.engine.eval_worker and config.obs_mode != "state":
        raise BenchError(f"engine.eval_worker=True forks the run, and renderers do not survive a fork: "
                         f"it needs obs_mode=state (this run: {config.obs_mode})")
    if config.base_rollout not in (None, "eval", "dropout"):
        raise BenchError(f"--set base_rollout={config.base_rollout}: expected eval or dropout")
    if config.sac.buffer_size is not None and config.sac.buffer_size < config.engine.num_envs:
        raise BenchError(f"sac.buffer_size={config.sac.buffer_size} is below engine.num_envs="
                         f"{config.engine.num_envs}: one decision stores a row per env")
    for fixed, want in (("task", spec.id), ("method_name", method), ("base", base), ("seed", seed),
                        ("base_profile", profile)):
        if getattr(config, fixed) != want:
            raise BenchError(f"--set {fixed}: use the command's own option instead")
    return config


def default_run_dir(config: RunConfig, overrides: list[str] | None, root: str | Path = "results/train") -> Path:
    variant = config.base or "nobase"
    if overrides:
        variant += "-" + hashlib.sha1(json.dumps(sorted(overrides)).encode()).hexdigest()[:8]
    return rundir.run_path(root, config.task, config.method_name, variant, config.seed)


# ---- provenance ---------------------------------------------------------------------------------

SNAPSHOT_FILE = "snapshot.json"  # in a code snapshot (SLURM jobs): the git state at submission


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
            "platform": platform.platform(), "cpu": cpu_model(), "cpu_signature": cpu_signature(),
            "torch_threads": torch.get_num_threads(),
            "seed": seed, **slurm}


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


FLOAT_FLAGS = ("avx", "avx2", "fma", "avx512f", "avx512_vnni", "avx512_bf16", "amx_tile", "amx_bf16")


def cpu_signature() -> str:
    """What decides a CPU's float kernels beyond its (often truncated) model name: vendor,
    family and model numbers and the vector instruction sets; two machines that both read "AMD
    EPYC" can differ here, and then in the last digits of a run."""
    fields, flags = {}, set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = (part.strip() for part in line.partition(":"))
            if key == "flags":
                flags = set(value.split())
                break
            fields.setdefault(key, value)
    except OSError:
        return platform.machine() or "unknown"
    isa = " ".join(f for f in FLOAT_FLAGS if f in flags)
    return f"{fields.get('vendor_id', '?')} family {fields.get('cpu family', '?')} model {fields.get('model', '?')}; {isa}"


# ---- the run ------------------------------------------------------------------------------------

def _same_config(stored: dict, current: dict, defaults: dict, path: str = "") -> str | None:
    """The first key where two resolved configs differ (None if they agree). A key the stored
    config lacks is fine when the current value is its default (``defaults``, same shape): fields
    added to bench later must not orphan old runs. ``engine.total_steps`` may differ (an extension)."""
    for key, value in current.items():
        full = f"{path}{key}"
        if key not in stored:
            if not isinstance(defaults, dict) or defaults.get(key, _NO_DEFAULT) != value:
                return full
        elif isinstance(value, dict) and isinstance(stored[key], dict):
            differs = _same_config(stored[key], value, defaults.get(key, {}) if isinstance(defaults, dict) else {},
                                   full + ".")
            if differs:
                return differs
        elif stored[key] != value and full != "engine.total_steps":
            return full
    return None


_NO_DEFAULT = object()


def _defaults(config: RunConfig) -> dict:
    """The dataclass defaults of every field of ``config``'s sections."""
    return to_dict(RunConfig(task=config.task, method_name=config.method_name, base=config.base,
                             base_profile=config.base_profile, seed=config.seed,
                             method=type(config.method)()))


def train_online(task: str, method: str, base: str | None = "bet", seed: int = 0, profile: str = "quick",
                 steps: int | None = None, overrides: list[str] | None = None, out: str | Path | None = None,
                 base_checkpoint: str | Path | None = None, demos: str | None = None,
                 plugins: list[str] | None = None, force: bool = False, progress: bool = True) -> dict:
    """Run (or resume, extend, repair, or skip if done) one online run; returns its summary."""
    plugin_records = [load_plugin(p) for p in plugins or []]
    try:
        config = resolve(task, method, base, seed, profile, steps, overrides)
    except BenchError as error:
        raise _plugin_hint(error, out) from None
    run_dir = Path(out) if out else default_run_dir(config, overrides)
    config_dict = {"config": to_dict(config), "base_checkpoint": str(base_checkpoint) if base_checkpoint else None,
                   "demos": demos}
    with rundir.RunLock(run_dir):
        if force:
            _clear(run_dir)
        state = rundir.inspect(run_dir)
        info, notes = _prepare(run_dir, state, config_dict["config"], _defaults(config))
        if info.get("skip"):
            changed = plugin_change(state.info.get("plugins"), plugin_records, config.method_name)
            if changed:  # the done run's results are the old file's: say so, once, on stderr
                print(f"note: {run_dir} is done, but {changed}; its results are the old file's: rerun with "
                      "--force to redo it with the new one, or give another --out", file=sys.stderr, flush=True)
            return {**state.info.get("summary", {}), "run_dir": str(run_dir), "status": "done", "skipped": True,
                    **({"plugin_changed": changed} if changed else {})}
        spec, cls = get_task(config.task), get_method(config.method_name)
        make_base, chunk, base_info = None, 1, {}
        if cls.uses_base:
            make_base, chunk, base_info = _base_factory(spec, config, base_checkpoint, demos, progress)
            if config.obs_mode != "state":
                base_info["encoder_dim"] = make_base.encoder.out_dim
            config_dict["base_checkpoint"] = base_info["checkpoint"]
        if config.engine.threads:  # as the engine will, so run.json records the count the run uses
            torch.set_num_threads(config.engine.threads)
        rundir.write_json(run_dir / rundir.CONFIG, config_dict)  # the same config, up to an extension's budget
        info.setdefault("created", time.strftime("%Y-%m-%dT%H:%M:%S"))
        info.update(task=config.task, method=config.method_name, base=config.base, seed=seed, profile=profile,
                    status="running", pid=os.getpid(), resumes=info.get("resumes", -1) + 1,
                    provenance=provenance(seed), base_policy=base_info, plugins=plugin_records,
                    started=time.strftime("%Y-%m-%dT%H:%M:%S"), error=None)
        for note in notes:
            info.setdefault("repairs", []).append(note)
        rundir.write_json(run_dir / rundir.INFO, info)
        return _run(config, run_dir, info, make_base, chunk, progress, _demo_loader(spec, config, demos, progress))


def plugin_change(stored: list | None, current: list[dict], method: str) -> str | None:
    """How the ``--plugin`` files now loaded differ from those a run recorded (run.json's
    ``plugins``): "PATH changed since the run was made (sha256 OLD -> NEW)"; None where none did.
    A file is the same one by its path, or by registering the run's method (a moved copy)."""
    changes = []
    for new in current:
        for old in (p for p in stored or [] if isinstance(p, dict) and p.get("sha256")):
            same_file = old.get("path") == new["path"] or method in set(old.get("methods") or []) & set(new["methods"])
            if same_file and old["sha256"] != new["sha256"]:
                changes.append(f"{new['path']} changed since the run was made "
                               f"(sha256 {old['sha256'][:12]} -> {new['sha256'][:12]})")
                break
    return "; ".join(changes) or None


def planned(run_dir: Path, config: RunConfig, plugin_records: list[dict]) -> str:
    """What ``bench train`` would do with ``run_dir`` for ``config``, in a few words (``bench
    run --dry-run``); reads the directory only."""
    state = rundir.inspect(run_dir)
    if state.status == "pending" and not state.config:
        return "new"
    if state.config and "config" in state.config:
        differs = _same_config(state.config["config"], to_dict(config), _defaults(config))
        if differs:
            return f"refused: holds another config ({differs})"
    old, new = state.engine.get("total_steps"), config.engine.total_steps
    if state.status == "done":
        if isinstance(old, int) and new > old:
            return f"done, extends {old:,} -> {new:,} env steps"
        changed = plugin_change(state.info.get("plugins"), plugin_records, config.method_name)
        return "done" + (f", but {changed}" if changed else "")
    if state.status == "running":
        return "running in another process"
    if state.status == "damaged":
        return "damaged: repaired from its checkpoint"
    if isinstance(old, int) and new < old:
        return f"refused: holds an unfinished run of {old:,} env steps"
    resume = "resumes" if (run_dir / rundir.CHECKPOINT).exists() else "starts over"
    return f"{state.status}: {resume}"


def _prepare(run_dir: Path, state: rundir.RunState, config: dict, defaults: dict) -> tuple[dict, list[dict]]:
    """run.json to continue from, and what was repaired; ``{"skip": True}`` for a done run."""
    notes = []
    if state.config and "config" in state.config:
        differs = _same_config(state.config["config"], config, defaults)
        if differs:
            raise BenchError(f"{run_dir} holds a run with a different config ({differs}); "
                             "use another --out or --force")
    info = dict(state.info)
    old_total = state.engine.get("total_steps")
    new_total = config["engine"]["total_steps"]
    if state.status == "done":
        if new_total <= old_total:
            return {"skip": True}, notes
        (run_dir / rundir.DONE).unlink()  # an extension: continue from the last checkpoint
        info.setdefault("extensions", []).append({"from": old_total, "to": new_total,
                                                  "at": time.strftime("%Y-%m-%dT%H:%M:%S")})
    elif state.status != "damaged" and old_total is not None and new_total < old_total:
        raise BenchError(f"{run_dir} holds an unfinished run of {old_total} steps; a smaller --steps "
                         f"({new_total}) would end it off its evaluation grid: use another --out or --force")
    elif state.status == "damaged":
        notes.append({"at": time.strftime("%Y-%m-%dT%H:%M:%S"), "problems": state.problems})
        (run_dir / rundir.DONE).unlink(missing_ok=True)
        try:
            rundir.RunFiles(run_dir).load_checkpoint()  # the metrics are rebuilt from it
        except rundir.Damaged as damage:
            notes.append({"problems": [str(damage)], "action": "started over"})
            _clear(run_dir)
            info = {}
        if any(rundir.INFO in p for p in state.problems):
            info = {}
    if state.status in ("done", "damaged"):
        info.pop("summary", None)
    stale = [name for name in (rundir.EVALS, rundir.TRAIN) if (run_dir / name).exists()]
    if stale and not (run_dir / rundir.CHECKPOINT).exists():
        # no checkpoint (git ignores them: a committed partial run arrives without one): the run
        # starts over, and an earlier start's rows must not stand as its progress meanwhile
        for name in stale:
            (run_dir / name).unlink()
        notes.append({"at": time.strftime("%Y-%m-%dT%H:%M:%S"), "problems": [f"{', '.join(stale)} without a "
                      "checkpoint"], "action": "started over"})
    return info, notes


def _clear(run_dir: Path) -> None:
    """Empty a run directory we hold the lock of (the lock file stays)."""
    for path in run_dir.iterdir():
        if path.name == rundir.LOCK:
            continue
        shutil.rmtree(path) if path.is_dir() else path.unlink()


def _run(config: RunConfig, run_dir: Path, info: dict, make_base, chunk: int, progress: bool, demos) -> dict:
    status, error, summary, engine = "failed", None, {}, None
    try:
        engine = build_engine(config, rundir.RunFiles(run_dir), make_base, chunk, progress,
                              tensorboard_dir=run_dir / "tensorboard" if config.engine.tensorboard else None,
                              demos=demos)
        info["method_resolved"] = engine.method.resolved()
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
        rundir.write_json(run_dir / rundir.INFO, info)
        if engine is not None:
            engine.close()
    if status == "done":
        rundir.atomic_write(run_dir / rundir.DONE, time.strftime("%Y-%m-%dT%H:%M:%S") + "\n")
    return {**summary, "run_dir": str(run_dir), "status": status, "error": error}


def _plugin_hint(error: BenchError, out) -> BenchError:
    """An unknown method in a run directory made with ``--plugin``: say which file it needs."""
    if out is None or "unknown method" not in str(error):
        return error
    try:
        plugins = rundir.read_json(Path(out) / rundir.INFO).get("plugins") or []
    except (FileNotFoundError, rundir.Damaged):
        return error
    if not plugins:
        return error
    files = " ".join(f"--plugin {p['path']}" for p in plugins)
    return BenchError(f"{error} (this run was made with {files})")


def build_engine(config: RunConfig, store, make_base=None, chunk: int = 1, progress: bool = True,
                 tensorboard_dir: Path | None = None, demos=None) -> Engine:
    """The engine for ``config``, with its envs and method built (seeded from the config);
    ``demos``: the method's demonstration loader (``MethodContext.demos``)."""
    from tasks.envs import make_vec_env

    spec, cls = get_task(config.task), get_method(config.method_name)
    torch.manual_seed(config.seed)
    encoder = getattr(make_base, "encoder", None)  # an image base's, at the env boundary
    obs_encoder = None
    if config.rl_encoder != "frozen" and cls.learns:  # raw frames to the base and to the networks' own encoder
        make_base, encoder, obs_encoder = _raw_frames(spec, make_base, config.rl_encoder)
    ctx = MethodContext(spec=spec, num_envs=config.engine.num_envs, eval_envs=config.engine.eval_envs,
                        make_base=make_base, base_arch=config.base, chunk=chunk, seed=config.seed,
                        generator=torch.Generator().manual_seed(config.seed + 2), demos=demos,
                        backbone=config.backbone, obs_dim=encoder.out_dim if encoder else spec.obs_dim)
    envs = dict(workers=config.engine.env_workers, obs_mode=config.obs_mode, encoder=encoder,
                sim_backend=config.engine.sim_backend)
    eval_env = make_vec_env(spec, config.engine.eval_envs, config.seed + 1, **envs)
    train_env = make_vec_env(spec, config.engine.num_envs, config.seed, **envs) if cls.learns else eval_env
    try:
        method = cls(config.method, ctx)
        return Engine(config.engine, config.sac, method, train_env, eval_env, store, config.seed,
                      progress=progress, label=f"{config.task} {config.method_name} seed={config.seed}",
                      tensorboard=_tensorboard(tensorboard_dir),
                      ppo=config.ppo if config.backbone == "ppo" else None, obs_encoder=obs_encoder)
    except BaseException:
        for env in {id(train_env): train_env, id(eval_env): eval_env}.values():
            env.close()
        raise


def _raw_frames(spec, make_base: BaseFactory, rl_encoder: str):
    """(base factory reading raw rows, the envs' ``RawFrames``, a builder of the networks' own
    encoder) for ``rl_encoder=drq``/``drq_base``."""
    from methods.base.vision import RawFrames, trainable_encoder
    from tasks.registry import suite_module

    raw = RawFrames(spec.obs_dim, suite_module(spec.suite).IMAGE_SHAPE)
    reading = copy.copy(make_base)
    reading.raw = raw
    base_encoder = make_base.encoder.module
    init = "base" if rl_encoder == "drq_base" else "scratch"
    return reading, raw, lambda: trainable_encoder(base_encoder, raw, init)


def _tensorboard(folder: Path | None):
    if folder is None:
        return None
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        raise BenchError("engine.tensorboard=true needs the tensorboard package: pip install tensorboard") from None
    return SummaryWriter(str(folder))


def _demo_loader(spec, config: RunConfig, demos_path, progress):
    """num_demos -> the task's demonstrations, from the source base training uses."""
    def load(num_demos: int | None = None):
        from bench.bases import task_demos

        return task_demos(spec, config.base_profile, demos_path, num_demos=num_demos, progress=progress,
                          file_hint="--demos TASK=PATH").dataset

    return load


def _base_factory(spec, config: RunConfig, checkpoint, demos, progress):
    if checkpoint is None:
        from bench.bases import obtain_base

        result, _ = obtain_base(spec.id, config.base, config.base_profile, seed=0, demos_path=demos,
                                progress=progress, obs_mode=config.obs_mode)
        checkpoint, info = result.checkpoint, {"offline_success": result.final_success,
                                               "offline_episodes": result.final_episodes}
    else:
        info = {}
    make_base, chunk, loaded = load_base(spec, config.base, checkpoint, config.base_rollout, config.obs_mode)
    return make_base, chunk, {**loaded, **info}


def file_sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class BaseFactory:
    """``(num_envs, seed) -> FrozenPolicy`` of one loaded base; ``encoder``: an image base's
    frozen ``FrameEncoder`` (the envs turn frames into its embeddings), None for a state base.
    ``raw``: the envs hand over ``RawFrames`` rows instead (``rl_encoder=drq``), which the
    policies encode themselves."""

    def __init__(self, model, stats, task_id: str, rollout_mode: str, encoder=None):
        self.model, self.stats, self.task_id, self.rollout_mode = model, stats, task_id, rollout_mode
        self.encoder = encoder
        self.raw = None

    def __call__(self, num_envs: int, seed: int):
        from methods.base.frozen import FrozenPolicy
        from methods.base.vision import PixelEncoder

        obs_encoder = None if self.raw is None else PixelEncoder(self.encoder.module, self.raw)
        return FrozenPolicy(self.model, self.stats, num_envs, seed=seed, task_id=self.task_id,
                            rollout_mode=self.rollout_mode, obs_encoder=obs_encoder)


def load_base(spec, arch: str, checkpoint, rollout_mode: str | None = None, obs_mode: str = "state"):
    """(make_base, chunk, info) for a base checkpoint of ``spec`` (``make_base``: a ``BaseFactory``)."""
    from methods.base.frozen import load_model, resolve_rollout_mode
    from methods.base.vision import VisualPolicy, acting_parts

    model, stats, payload = load_model(checkpoint, spec.id)
    if payload["arch"] != arch:
        raise BenchError(f"base checkpoint {checkpoint} is a {payload['arch']}, not --base {arch}")
    if isinstance(model, VisualPolicy) != (obs_mode == "rgb"):
        sees = "camera frames (an image base): run it with --obs-mode rgb" if isinstance(model, VisualPolicy) else \
            "states: --obs-mode rgb needs a base trained with `bench train-base ... --obs-mode rgb`"
        raise BenchError(f"base checkpoint {checkpoint} sees {sees}")
    if (model.obs_dim, model.act_dim) != (spec.obs_dim, spec.act_dim):
        raise BenchError(f"base checkpoint {checkpoint} has dims {(model.obs_dim, model.act_dim)}, "
                         f"the task {(spec.obs_dim, spec.act_dim)}")
    model, stats, encoder = acting_parts(model, stats)
    mode = resolve_rollout_mode(model, payload, rollout_mode)
    # the weights' digest: the same recipe retrained on another CPU gives other floats at the same path
    info = {"checkpoint": str(checkpoint), "sha256": file_sha256(checkpoint), "arch": payload["arch"],
            "rollout_mode": mode}
    return BaseFactory(model, stats, spec.id, mode, encoder), model.act_horizon, info

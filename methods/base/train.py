"""Offline training of base policies, with periodic real-env evaluation and checkpoint selection.

``fit`` trains one architecture on one task's demonstrations, evaluates it every ``eval.every``
steps on ``eval.episodes`` fixed-seed episodes, hands every evaluated checkpoint with its
success to a sink (to pick a deliberately weak one later) and marks the best, then
re-evaluates the best on ``eval.final_episodes`` fresh seeds so the reported success is not the
maximum of noisy selections. Where the files go is the sink's business (``bench.bases``, the
base-policy store, which also returns a stored run instead of training again).
"""

from __future__ import annotations

import copy
import json
import sys
import time
from dataclasses import dataclass, field, replace
from typing import Protocol

import numpy as np
import torch

from methods.base.frozen import FrozenPolicy, Normalizer, check_rollout_mode
from methods.base.models import BaseModel, WindowSpec, get_arch
from methods.base.vision import FrameEncoder, ImageEncoder, VisionConfig, VisualPolicy, acting_parts
from methods.config import apply_overrides
from methods.evaluation import evaluate
from tasks.dataset import DemoDataset, NormStats
from tasks.envs import make_vec_env
from tasks.errors import BenchError, unknown_choice
from tasks.registry import TaskSpec, suite_module

PROFILES = ("quick", "paper")


@dataclass
class OptimConfig:
    """Args:
    steps: gradient steps.
    batch_size: windows per step.
    lr: AdamW learning rate.
    weight_decay: AdamW weight decay.
    beta1: AdamW first-moment decay (Diffusion Policy uses 0.95).
    warmup: linear warm-up steps, then cosine decay (0 = constant learning rate).
    ema_decay: EMA of the weights used for evaluation (0 = none; Diffusion Policy uses it).
    grad_clip: gradient-norm clip.
    obs_noise: std of Gaussian noise added to each batch's z-scored observations (0 = none): a
        common behaviour-cloning regulariser that widens the states a policy acts well from.
    obs_std_floor: lower bound on each observation dim's std in the z-scoring (0 = the dataset's
        std as is). A dim the demos barely vary (StackCube's cube-B height: std 7e-5 m) turns a
        sub-millimetre change into a z-score far outside training; the floor is stored with the
        checkpoint's statistics, so every rollout of the base sees the same scaling. (Measured:
        it does not make the StackCube BeT less fragile; docs/base-policies.md, "Observation std floor".)
    obs_zscore: z-score the observations by the dataset's statistics (False: the env's raw values,
        as the official ManiSkill code trains; the checkpoint then stores mean 0 and std 1).
    """

    steps: int = 1000
    batch_size: int = 256
    lr: float = 1e-4
    weight_decay: float = 1e-4
    beta1: float = 0.9
    warmup: int = 0
    ema_decay: float = 0.0
    grad_clip: float = 10.0
    obs_noise: float = 0.0
    obs_std_floor: float = 0.0
    obs_zscore: bool = True


@dataclass
class EvalConfig:
    """Args:
    every: evaluate every this many gradient steps (and at the end).
    episodes: episodes per selection evaluation (fixed seeds).
    final_episodes: episodes of the final evaluation of the best checkpoint (fresh seeds).
    envs: parallel evaluation envs.
    model_split: objects the evaluation uses (the demos' "source" objects: no leak to targets).
    rollout_mode: how the base acts in these evaluations, which select its checkpoint, and the mode
        its checkpoints record as preferred (online runs and the probe use it unless told otherwise):
        ``eval`` or ``dropout`` (BeT with dropout kept on, as the official code runs it).
    """

    every: int = 500
    episodes: int = 20
    final_episodes: int = 100
    envs: int = 10
    model_split: str = "source"
    rollout_mode: str = "eval"


@dataclass
class BaseTrainConfig:
    arch: str
    model: object
    optim: OptimConfig = field(default_factory=OptimConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    seed: int = 0
    num_demos: int | None = None
    vision: VisionConfig | None = None  # set: an image base (``methods.base.vision``)


def default_config(arch: str, suite: str, profile: str, obs_mode: str = "state") -> BaseTrainConfig:
    """The paper's settings (appendix ``tab:bet_train``, ``tab:diffusion_train``) or a CPU-sized
    profile; ``obs_mode="rgb"`` adds the image encoder's defaults."""
    if profile not in PROFILES:
        raise unknown_choice("profile", profile, PROFILES)
    if obs_mode not in ("state", "rgb"):
        raise unknown_choice("obs_mode", obs_mode, ("state", "rgb"))
    config = _default_config(arch, suite, profile)
    if obs_mode == "state":
        return config
    large = suite_module(suite).IMAGE_SHAPE[0] >= 128  # Adroit's frames: the quick profile pools them
    return replace(config, vision=VisionConfig(pool=2 if profile == "quick" and large else 1))


def _default_config(arch: str, suite: str, profile: str) -> BaseTrainConfig:
    _, model_cls = get_arch(arch)
    model = model_cls()
    if profile == "paper":
        if arch == "bet":
            optim = OptimConfig(steps=200_000 if suite == "maniskill" else 5_000, batch_size=2048,
                                lr=1e-4, weight_decay=2e-4)
        elif arch == "diffusion":
            optim = OptimConfig(steps=200_000, batch_size=1024, lr=1e-4, weight_decay=1e-6, beta1=0.95,
                                warmup=500, ema_decay=0.999)
        else:
            optim = OptimConfig(steps=200_000 if suite == "maniskill" else 5_000, batch_size=1024, lr=1e-4)
        evals = EvalConfig(every=5_000 if arch != "diffusion" else 10_000, episodes=100, final_episodes=100)
        if suite == "adroit" and arch != "diffusion":
            evals = replace(evals, every=500)
        return BaseTrainConfig(arch, model, optim, evals)
    # quick: a few minutes per run on a 2-core CPU (measured step costs: BeT ~100 ms and
    # Diffusion Policy ~250 ms at batch 64 (~130 ms at 32), RNN ~130 ms, MLP/CNN < 50 ms at batch 256)
    if arch == "diffusion":
        optim = OptimConfig(steps=4000, batch_size=32, lr=1e-3, weight_decay=1e-6, beta1=0.95,
                            warmup=100, ema_decay=0.99)
    elif arch in ("bet", "rnn"):  # ManiSkill's precise stacking needs more steps than Door
        optim = OptimConfig(steps=8000 if suite == "maniskill" else 2000, batch_size=64, lr=1e-3,
                            weight_decay=2e-4, warmup=100)
    else:
        optim = OptimConfig(steps=3000, batch_size=256, lr=1e-3, weight_decay=1e-4, warmup=100)
    every = optim.steps // 4
    return BaseTrainConfig(arch, model, optim, EvalConfig(every=every, episodes=20, final_episodes=100))


def resolve_config(arch: str, spec: TaskSpec, profile: str, overrides: list[str], seed: int,
                   obs_mode: str = "state") -> BaseTrainConfig:
    config = replace(default_config(arch, spec.suite, profile, obs_mode), seed=seed)
    config = apply_overrides(config, overrides)
    if config.vision is not None and config.optim.obs_noise:
        raise BenchError("optim.obs_noise is for state bases; an image base is augmented by vision.shift")
    if config.optim.steps < 1 or config.optim.batch_size < 1 or config.optim.lr <= 0:
        raise BenchError("optim.steps and optim.batch_size must be >= 1 and optim.lr > 0")
    if config.optim.obs_noise < 0 or config.optim.obs_std_floor < 0:
        raise BenchError(f"optim.obs_noise and optim.obs_std_floor must be >= 0, got "
                         f"{config.optim.obs_noise} and {config.optim.obs_std_floor}")
    if not config.optim.obs_zscore and config.optim.obs_std_floor:
        raise BenchError("optim.obs_std_floor applies to z-scored observations; drop it with optim.obs_zscore=False")
    if config.eval.every < 1 or config.eval.episodes < 1 or config.eval.envs < 1:
        raise BenchError("eval.every, eval.episodes and eval.envs must be >= 1")
    if config.eval.model_split not in ("source", "target", "all"):
        raise unknown_choice("eval.model_split", config.eval.model_split, ["source", "target", "all"])
    if config.eval.rollout_mode != "eval":  # needs a network with dropout: built only to check that
        model_cls, _ = get_arch(arch)
        check_rollout_mode(model_cls(spec.obs_dim, spec.act_dim, config.model), config.eval.rollout_mode)
    return config


class WindowSampler:
    """All training windows of a dataset as index tables into flat, normalised tensors."""

    def __init__(self, dataset: DemoDataset, window: WindowSpec, norm: Normalizer):
        self.obs = norm.obs(torch.from_numpy(np.concatenate([e.observations for e in dataset.episodes])))
        self.actions = norm.action(torch.from_numpy(np.concatenate([e.actions for e in dataset.episodes])))
        obs_rows, act_rows, start = [], [], 0
        for e in dataset.episodes:
            t = np.arange(len(e))[:, None]
            o = np.clip(t + np.arange(-window.obs_horizon + 1, 1)[None], 0, len(e) - 1)
            a = np.clip(t + window.act_start + np.arange(window.act_len)[None], 0, len(e) - 1)
            obs_rows.append(o + start)
            act_rows.append(a + start)
            start += len(e)
        self.obs_index = torch.from_numpy(np.concatenate(obs_rows))
        self.act_index = torch.from_numpy(np.concatenate(act_rows))

    def __len__(self) -> int:
        return len(self.obs_index)

    def batch(self, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.obs[self.obs_index[idx]], self.actions[self.act_index[idx]]


class ImageWindowSampler(WindowSampler):
    """Windows of (raw states, uint8 frames): an image base's encoder scales its own inputs."""

    def __init__(self, dataset: DemoDataset, window: WindowSpec, norm: Normalizer):
        super().__init__(dataset, window, norm)
        if any(e.images is None for e in dataset.episodes):
            raise BenchError("an image base needs image demonstrations (tasks.image_demos)")
        self.obs = torch.from_numpy(np.concatenate([e.observations for e in dataset.episodes]))
        self.images = torch.from_numpy(np.concatenate([e.images for e in dataset.episodes]))

    def batch(self, idx):
        rows = self.obs_index[idx]
        return (self.obs[rows], self.images[rows]), self.actions[self.act_index[idx]]


def _lr_lambda(optim: OptimConfig):
    def f(step: int) -> float:
        if optim.warmup <= 0:
            return 1.0
        if step < optim.warmup:
            return (step + 1) / optim.warmup
        progress = (step - optim.warmup) / max(1, optim.steps - optim.warmup)
        return float(0.5 * (1 + np.cos(np.pi * min(progress, 1.0))))  # a plain float: resume states load weights-only
    return f


RESUME_EVERY = 100  # steps between resume states: the log cadence, so no loss is left unlogged in one


class TrainSink(Protocol):
    """Where ``fit`` puts its checkpoints, logs and resume state."""

    def save_checkpoint(self, step: int, model: BaseModel, stats, task_id: str, metrics: dict,
                        rollout_mode: str = "eval") -> str: ...
    def set_best(self, name: str) -> None: ...
    def write_logs(self, log_rows: list[dict], evals: list[dict]) -> None: ...
    def save_resume(self, state: dict) -> None: ...
    def load_resume(self) -> dict | None: ...


def fit(spec: TaskSpec, dataset: DemoDataset, config: BaseTrainConfig, sink: TrainSink, progress: bool) -> dict:
    """Train, evaluate and select; returns the run's result (best/final success, evaluations)."""
    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(config.seed)
    arch_cls, _ = get_arch(config.arch)
    stats = training_stats(dataset, config.optim)
    norm = Normalizer(stats)
    eval_encoder = None
    if config.vision is None:
        model: BaseModel = arch_cls(spec.obs_dim, spec.act_dim, config.model)
        sampler = WindowSampler(dataset, model.window, norm)
    else:
        encoder = ImageEncoder(config.vision, spec.obs_dim, spec.proprio_dim, len(suite_module(spec.suite).CAMERAS))
        encoder.set_state_stats(stats)
        model = VisualPolicy(arch_cls(encoder.out_dim, spec.act_dim, config.model), encoder)
        sampler = ImageWindowSampler(dataset, model.window, norm)
        eval_encoder = FrameEncoder(copy.deepcopy(encoder))
    model.prepare(sampler.actions, generator)
    o = config.optim
    opt = torch.optim.AdamW(model.parameters(), lr=o.lr, betas=(o.beta1, 0.999), weight_decay=o.weight_decay)
    schedule = torch.optim.lr_scheduler.LambdaLR(opt, _lr_lambda(o))
    ema = copy.deepcopy(model).requires_grad_(False) if o.ema_decay > 0 else None
    eval_env = make_vec_env(spec, config.eval.envs, seed=config.seed, model_split=config.eval.model_split,
                            obs_mode="state" if eval_encoder is None else "rgb", encoder=eval_encoder)
    evals, log_rows, best, best_model = [], [], (-1.0, 0), None
    mode = config.eval.rollout_mode
    first, elapsed = 1, 0.0
    state = sink.load_resume()
    if state is not None:  # a killed run goes on from its last resume state, to the same weights
        records = json.loads(state["records"])
        first, elapsed, best = state["step"] + 1, state["elapsed"], tuple(records["best"])
        log_rows, evals = records["log_rows"], records["evals"]
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        schedule.load_state_dict(state["schedule"])
        if ema is not None:
            ema.load_state_dict(state["ema"])
        if state["best_model"] is not None:
            best_model = copy.deepcopy(ema if ema is not None else model)
            best_model.load_state_dict(state["best_model"])
        generator.set_state(state["generator"])
        torch.set_rng_state(state["torch_rng"])
        if progress:
            print(f"{config.arch} {spec.id}: resuming at step {first} of {o.steps}", file=sys.stderr, flush=True)
    start, losses = time.time() - elapsed, []
    bar = _bar(o.steps, f"{config.arch} {spec.id}", progress)
    bar.update(first - 1)
    try:
        for step in range(first, o.steps + 1):
            model.train()
            obs, actions = sampler.batch(torch.randint(len(sampler), (o.batch_size,), generator=generator))
            if o.obs_noise > 0:  # drawn only when on, so bases trained without it keep their numbers
                obs = obs + o.obs_noise * torch.randn(obs.shape, generator=generator)
            loss = model.loss(obs, actions)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), o.grad_clip)
            opt.step()
            schedule.step()
            if ema is not None:  # warm-up so early evaluations are not dominated by the init
                _ema_update(ema, model, min(o.ema_decay, (1 + step) / (10 + step)))
            losses.append(loss.detach())
            if step % 100 == 0 or step == o.steps:
                mean_loss = float(torch.stack(losses).mean())
                if not np.isfinite(mean_loss):
                    raise BenchError(f"training diverged at step {step}: loss {mean_loss}")
                log_rows.append({"step": step, "loss": mean_loss, "lr": schedule.get_last_lr()[0],
                                 "wall_time": round(time.time() - start, 2)})
                losses = []
                bar.set_postfix(loss=f"{mean_loss:.4f}", best=f"{max(best[0], 0):.2f}")
                sink.write_logs(log_rows, evals)
            if step % config.eval.every == 0 or step == o.steps:
                policy_model = ema if ema is not None else model
                metrics = _evaluate(policy_model, stats, eval_env, config.eval.episodes, config.seed, mode)
                name = sink.save_checkpoint(step, policy_model, stats, spec.id, metrics, mode)
                evals.append({"step": step, "wall_time": round(time.time() - start, 2),
                              "checkpoint": name, **metrics})
                if metrics["success_once"] > best[0]:  # strict: the first maximum is kept
                    best, best_model = (metrics["success_once"], step), copy.deepcopy(policy_model)
                    sink.set_best(name)
                if progress and bar.disable:  # plain lines instead of a bar in log files
                    print(f"{config.arch} {spec.id}: step {step}/{o.steps}, eval success "
                          f"{metrics['success_once']:.2f}, best {best[0]:.2f}, "
                          f"{time.time() - start:.0f} s", file=sys.stderr, flush=True)
                sink.write_logs(log_rows, evals)
            if step % RESUME_EVERY == 0 or step == o.steps:  # after the step's log row and evaluation
                sink.save_resume({
                    "step": step, "elapsed": time.time() - start,
                    "records": json.dumps({"best": best, "log_rows": log_rows, "evals": evals}, default=float),
                    "model": model.state_dict(),
                    "optimizer": opt.state_dict(), "schedule": schedule.state_dict(),
                    "ema": None if ema is None else ema.state_dict(),
                    "best_model": None if best_model is None else best_model.state_dict(),
                    "generator": generator.get_state(), "torch_rng": torch.get_rng_state()})
            bar.update(1)
        bar.close()
        train_time = time.time() - start
        final = _evaluate(best_model, stats, eval_env, config.eval.final_episodes, config.seed + 1, mode)
    finally:
        eval_env.close()
    return {"best_eval_success": best[0], "best_step": best[1], "final_success": final["success_once"],
            "final_success_at_end": final["success_at_end"], "final_episodes": config.eval.final_episodes,
            "final_mean_length": final["length"], "steps": o.steps, "train_time": round(train_time, 1),
            "wall_time": round(time.time() - start, 1), "evals": evals,
            "parameters": sum(p.numel() for p in model.parameters())}


@torch.no_grad()
def _ema_update(ema: BaseModel, model: BaseModel, decay: float) -> None:
    for e, p in zip(ema.parameters(), model.parameters()):
        e.lerp_(p, 1 - decay)
    for e, b in zip(ema.buffers(), model.buffers()):
        e.copy_(b)


def training_stats(dataset: DemoDataset, optim: OptimConfig) -> NormStats:
    """The dataset's statistics with ``optim.obs_std_floor`` applied (the same values at 0), or
    the identity on observations without ``optim.obs_zscore``."""
    stats = dataset.stats
    if not optim.obs_zscore:
        return replace(stats, obs_mean=np.zeros_like(stats.obs_mean), obs_std=np.ones_like(stats.obs_std))
    return replace(stats, obs_std=np.maximum(stats.obs_std, optim.obs_std_floor).astype(np.float32))


def _evaluate(model: BaseModel, stats: NormStats, env, episodes: int, seed: int, mode: str = "eval") -> dict:
    model, stats, encoder = acting_parts(copy.deepcopy(model), stats)
    if encoder is not None:  # an image base: its encoder at the env boundary, its policy on embeddings
        env.encoder = encoder
    policy = FrozenPolicy(model, stats, env.num_envs, seed=seed, rollout_mode=mode)
    return evaluate(env, policy.act, policy.reset, episodes, seed).metrics()


def _bar(total: int, label: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=label, unit="step", disable=not enabled or not sys.stderr.isatty())

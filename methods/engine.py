"""The online RL engine every method runs on: collect, update, evaluate, log, checkpoint.

One loop for all methods. Per decision it asks the method for actions (a chunk of env steps
for chunked bases; env steps are always counted in simulator steps), steps the envs, lets the
method record what belongs to s', stores one transition per env (reward summed over the chunk
and shifted by ``reward_shift``: sparse success {0, 1} becomes {-1, 0}; ``terminated`` stops
bootstrapping, truncation does not, and ``next_obs`` is the true final observation), and after
every ``training_freq`` decisions runs ``training_freq * utd`` SAC updates once learning starts.

Evaluation follows one protocol (``methods.evaluation``): fixed seeds, exactly E episodes, the
deterministic policy; at step 0 the base alone, then every ``eval_every`` env steps and at the
end. Metrics are tidy rows (``eval.csv``, and ``train.csv`` in long format) rewritten
atomically.

Resuming. Every ``checkpoint_every`` env steps the engine ends all training episodes in
progress (stored as time-limit truncations, which SAC bootstraps through) and saves networks,
optimisers, entropy coefficient, RNG states, counters, method state, metrics and optionally the
buffer. Because the cut happens in uninterrupted runs too, a run killed at any moment and
restarted from its last checkpoint produces exactly the same metrics on CPU.
"""

from __future__ import annotations

import csv
import io
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from methods.evaluation import EvalResult, evaluate
from methods.method import EVAL, EVAL_BASE, EXPLORE, WARMUP, Method
from methods.replay import ReplayBuffer
from methods.sac import SACAgent, SACConfig

CHECKPOINT_FORMAT = 1


class Diverged(RuntimeError):
    """A loss became NaN or infinite."""


@dataclass
class EngineConfig:
    """The loop's budget and cadence (all in env steps unless said otherwise).

    Args:
        total_steps: simulator steps of training, summed over envs.
        num_envs: parallel training envs.
        eval_every: env steps between evaluations (plus one at step 0 and one at the end).
        eval_episodes: episodes per evaluation (exactly this many, fixed seeds).
        eval_envs: parallel evaluation envs.
        checkpoint_every: env steps between checkpoints (each ends the training episodes in progress).
        log_every: env steps between training-log rows.
        save_buffer: include the replay buffer in checkpoints (needed for an exact resume).
        reward_shift: added to each decision's summed reward (-1: sparse success -> {-1, 0}).
        threads: torch CPU threads (None: torch's default).
    """

    total_steps: int = 100_000
    num_envs: int = 4
    eval_every: int = 10_000
    eval_episodes: int = 50
    eval_envs: int = 4
    checkpoint_every: int = 10_000
    log_every: int = 2_000
    save_buffer: bool = True
    reward_shift: float = -1.0
    threads: int | None = None

    def __post_init__(self):
        for name in ("total_steps", "num_envs", "eval_every", "eval_episodes", "eval_envs",
                     "checkpoint_every", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")


class Engine:
    """Runs one method on one task into ``run_dir``.

    Args:
        cfg: the loop's settings.
        sac: the SAC settings.
        method: the method instance (already built with its context).
        train_env / eval_env: ``VecTaskEnv``-like envs.
        run_dir: where metrics and checkpoints go.
        seed: the run's seed (network init, sampling, evaluation seeds).
        progress: print a line per evaluation on stderr.
    """

    def __init__(self, cfg: EngineConfig, sac: SACConfig, method: Method, train_env, eval_env, run_dir: Path,
                 seed: int, progress: bool = True, label: str = ""):
        self.cfg, self.sac, self.method, self.env, self.eval_env = cfg, sac, method, train_env, eval_env
        self.run_dir, self.seed, self.progress, self.label = Path(run_dir), seed, progress, label
        self.ckpt_path = self.run_dir / "checkpoints" / "last.pt"
        self.generator = torch.Generator().manual_seed(seed + 1)
        self.agent = SACAgent(sac, method.actor_in_dim, method.actor_out_dim, train_env.obs_dim,
                              method.critic_action_dim) if method.learns else None
        method.attach(self.agent)
        fields = {"obs": train_env.obs_dim, "next_obs": train_env.obs_dim, "actor_out": method.actor_out_dim,
                  "reward": 0, "terminated": 0, **method.extra_fields()}
        capacity = self.sac.buffer_size or math.ceil(cfg.total_steps / method.chunk) + train_env.num_envs
        self.buffer = ReplayBuffer(capacity, fields) if method.learns else None
        self.env_steps = self.decisions = self.updates = self.pending = 0
        self.next_eval, self.next_checkpoint, self.next_log = 0, cfg.checkpoint_every, cfg.log_every
        self.seconds = {"collect": 0.0, "update": 0.0, "eval": 0.0}
        self.base_seconds_offset = 0.0
        self.eval_rows: list[dict] = []
        self.train_rows: list[dict] = []
        self.obs: torch.Tensor | None = None
        self._since_log = self._fresh_log_window()

    def close(self) -> None:
        self.env.close()
        if self.eval_env is not self.env:
            self.eval_env.close()

    # ---- the loop -------------------------------------------------------------------------------
    def run(self) -> dict:
        if self.cfg.threads:
            torch.set_num_threads(self.cfg.threads)
        resumed = self._resume()
        self._wall_start = time.perf_counter() - self._wall_before
        if not self.method.learns:
            return self._evaluate_frozen()
        if not resumed:
            self.obs = self.env.reset()
        while True:
            while self.next_eval <= min(self.env_steps, self.cfg.total_steps):
                self._eval_row(self.next_eval)
                self.next_eval = self._grid_after(self.next_eval)
            if self.env_steps >= self.cfg.total_steps:
                break
            self._decision()
            if self.env_steps >= self.next_log:
                self._log_row()
                self.next_log += self.cfg.log_every
            if self.env_steps >= self.next_checkpoint and self.env_steps < self.cfg.total_steps:
                self.next_checkpoint += self.cfg.checkpoint_every  # before saving: the resumed run must not cut again
                self._cut_episodes()
                self.checkpoint()
        self.checkpoint()
        return self.summary()

    def _grid_after(self, step: int) -> int:
        nxt = step + self.cfg.eval_every
        return self.cfg.total_steps if step < self.cfg.total_steps < nxt else nxt

    def _decision(self) -> None:
        cfg, env, method = self.cfg, self.env, self.method
        start = time.perf_counter()
        warm = len(self.buffer) < self.sac.learning_starts
        out = method.act(self.obs, WARMUP if warm else EXPLORE, self.decisions)
        n = env.num_envs
        obs0 = self.obs
        reward = torch.zeros(n)
        terminated = torch.zeros(n, dtype=torch.bool)
        done = torch.zeros(n, dtype=torch.bool)
        final_obs = obs0.clone()
        episodes = []
        obs = obs0
        for j in range(method.chunk):
            active = ~done
            if j > 0:
                method.observe(obs, active)
            step = env.step(out.action[:, j], active.numpy() if j > 0 else None)
            self.env_steps += int(active.sum())
            reward += step.reward
            terminated |= step.terminated
            finished = step.done & active
            final_obs[active] = step.final_obs[active]
            done |= finished
            episodes += step.episodes
            obs = step.obs
            if done.all():
                break
        self.obs = obs
        extras = method.after_decision(obs, final_obs, done)
        self.buffer.add({"obs": obs0, "next_obs": final_obs, "actor_out": out.actor_out,
                         "reward": reward + cfg.reward_shift, "terminated": terminated.float(),
                         **out.extras, **extras})
        self.decisions += n
        self.pending += n
        method.on_episodes(episodes)
        for ep in episodes:
            self._since_log["success"].append(float(ep.success_once))
            self._since_log["return"].append(ep.episode_return)
            self._since_log["length"].append(ep.length)
        self.seconds["collect"] += time.perf_counter() - start
        if len(self.buffer) >= self.sac.learning_starts:
            while self.pending >= self.sac.training_freq:
                self.pending -= self.sac.training_freq
                self._update_round()
        else:
            self.pending %= self.sac.training_freq

    def _update_round(self) -> None:
        start = time.perf_counter()
        sums: dict[str, torch.Tensor] = {}
        for _ in range(self.sac.updates_per_round):
            batch = self.buffer.sample(self.sac.batch_size, self.generator)
            for key, value in self.agent.update(batch, self.method, self.generator).items():
                sums[key] = sums[key] + value if key in sums else value
        self.updates += self.sac.updates_per_round
        if not bool(torch.isfinite(sums["critic_loss"] + sums["actor_loss"])):  # one host sync per round
            raise Diverged(f"non-finite loss at env step {self.env_steps} (update {self.updates}): "
                           f"critic {float(sums['critic_loss']):.3g}, actor {float(sums['actor_loss']):.3g}")
        window = self._since_log
        window["updates"] += self.sac.updates_per_round
        for key, value in sums.items():
            window["losses"][key] = window["losses"].get(key, 0.0) + value
        self.seconds["update"] += time.perf_counter() - start

    def _cut_episodes(self) -> None:
        """End every training episode in progress as a truncation and start the next ones in
        renewed envs.

        The transitions already stored stay as they are: not terminated, with the true s' and
        the base action there, which is what a truncation bootstraps from."""
        done = torch.ones(self.env.num_envs, dtype=torch.bool)
        final_obs = self.obs
        for env in {id(self.env): self.env, id(self.eval_env): self.eval_env}.values():
            env.renew()  # fresh simulators, as a resumed run has
        self.obs = self.env.restart(list(range(self.env.num_envs)))
        self.method.after_decision(self.obs, final_obs, done)

    # ---- evaluation ---------------------------------------------------------------------------
    def evaluate(self, mode: str = EVAL, episodes: int | None = None) -> EvalResult:
        """Evaluate the method's current policy (``mode``: EVAL, EVAL_BASE or CURRICULUM)."""
        start = time.perf_counter()
        result = evaluate(self.eval_env, lambda o: self.method.eval_act(o, mode), self.method.reset_eval,
                          episodes or self.cfg.eval_episodes, seed=self.seed)
        self.seconds["eval"] += time.perf_counter() - start
        return result

    def _eval_row(self, grid_step: int) -> None:
        at_start = grid_step == 0
        base_alone = at_start and self.method.uses_base
        result = self.evaluate(EVAL_BASE if base_alone else EVAL)
        extra = self.method.on_eval(self, result, grid_step)
        row = {"env_step": grid_step, "env_steps_actual": self.env_steps, "decisions": self.decisions,
               "updates": self.updates, "wall_time": round(self._wall(), 2),
               "policy": "base" if base_alone else "learned", **result.metrics(), **extra}
        self.eval_rows.append(row)
        self._write_csv("eval.csv", self.eval_rows)
        if self.progress:
            base = self.eval_rows[0]["success_once"]
            print(f"[{self.label}] step {grid_step}/{self.cfg.total_steps}: success {row['success_once']:.2f} "
                  f"(step 0: {base:.2f}), {self._sps():.0f} env-steps/s", file=sys.stderr, flush=True)

    def _evaluate_frozen(self) -> dict:
        """A method that does not learn: one evaluation of the base, recorded at every grid step."""
        result = self.evaluate(EVAL_BASE)
        step = 0
        while True:
            self.eval_rows.append({"env_step": step, "env_steps_actual": 0, "decisions": 0, "updates": 0,
                                   "wall_time": round(self._wall(), 2), "policy": "base", "evaluated_at": 0,
                                   **result.metrics()})
            if step >= self.cfg.total_steps:
                break
            step = self._grid_after(step)
        self._write_csv("eval.csv", self.eval_rows)
        return self.summary()

    # ---- metrics ------------------------------------------------------------------------------
    def _fresh_log_window(self) -> dict:
        return {"success": [], "return": [], "length": [], "losses": {}, "updates": 0,
                "env_steps": self.env_steps, "seconds": dict(self.seconds)}

    def _wall(self) -> float:
        return time.perf_counter() - self._wall_start

    def _sps(self) -> float:
        return self.env_steps / max(self.seconds["collect"] + self.seconds["update"], 1e-9)

    def base_seconds(self) -> float:
        bases = [getattr(self.method, n, None) for n in ("base", "eval_base")]
        return self.base_seconds_offset + sum(b.compute_seconds for b in bases if b is not None)

    def _log_row(self) -> None:
        window = self._since_log
        values: dict[str, float] = {}
        if window["success"]:
            values.update(train_success=sum(window["success"]) / len(window["success"]),
                          train_return=sum(window["return"]) / len(window["return"]),
                          train_length=sum(window["length"]) / len(window["length"]),
                          train_episodes=len(window["success"]))
        if window["updates"]:
            values.update({k: float(v) / window["updates"] for k, v in window["losses"].items()})
        steps = self.env_steps - window["env_steps"]
        spent = {k: self.seconds[k] - window["seconds"].get(k, 0.0) for k in self.seconds}
        values.update(sps=steps / max(spent["collect"] + spent["update"], 1e-9),
                      collect_seconds=self.seconds["collect"], update_seconds=self.seconds["update"],
                      eval_seconds=self.seconds["eval"], base_seconds=self.base_seconds(),
                      updates=self.updates, buffer_size=len(self.buffer), **self.method.train_metrics())
        wall = round(self._wall(), 2)
        self.train_rows += [{"env_step": self.env_steps, "wall_time": wall, "key": k, "value": v}
                            for k, v in values.items()]
        self._write_csv("train.csv", self.train_rows)
        self._since_log = self._fresh_log_window()

    def _write_csv(self, name: str, rows: list[dict]) -> None:
        columns: list[str] = []
        for row in rows:
            columns += [k for k in row if k not in columns]
        text = io.StringIO()
        writer = csv.DictWriter(text, fieldnames=columns, lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)
        atomic_write(self.run_dir / name, text.getvalue())

    def summary(self) -> dict:
        evals = self.eval_rows
        learned = [r["success_once"] for r in evals]
        return {"status": "done", "env_steps": self.env_steps, "updates": self.updates,
                "base_success": evals[0]["success_once"] if evals else None,
                "final_success": evals[-1]["success_once"] if evals else None,
                "best_success": max(learned) if learned else None,
                "wall_time": round(self._wall(), 1), "env_steps_per_s": round(self._sps(), 1),
                "seconds": {k: round(v, 1) for k, v in self.seconds.items()} | {"base": round(self.base_seconds(), 1)}}

    # ---- checkpoints --------------------------------------------------------------------------
    def checkpoint(self) -> None:
        state = {
            "format": CHECKPOINT_FORMAT,
            "counters": {"env_steps": self.env_steps, "decisions": self.decisions, "updates": self.updates,
                         "pending": self.pending, "next_eval": self.next_eval,
                         "next_checkpoint": self.next_checkpoint, "next_log": self.next_log},
            "seconds": dict(self.seconds), "base_seconds": self.base_seconds(), "wall": self._wall(),
            "agent": self.agent.state_dict() if self.agent else None,
            "optimizers": {n: getattr(self.agent, n).state_dict() for n in
                           ("actor_optim", "critic_optim", "entropy_optim")} if self.agent else None,
            "method": self.method.state_dict(),
            "rng": {"engine": self.generator.get_state(), "method": self.method.generator.get_state(),
                    "torch": torch.get_rng_state()},
            "env": self.env.state_dict(), "obs": self.obs,
            "buffer": self.buffer.state_dict() if self.buffer is not None and self.cfg.save_buffer else None,
            "eval_rows": self.eval_rows, "train_rows": self.train_rows,
            "log_window": self._since_log,
        }
        self.ckpt_path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.ckpt_path.with_name(self.ckpt_path.name + ".tmp")
        torch.save(state, tmp)
        os.replace(tmp, self.ckpt_path)

    def _resume(self) -> bool:
        self._wall_before = 0.0
        if not self.ckpt_path.exists():
            return False
        state = torch.load(self.ckpt_path, map_location="cpu", weights_only=True)
        if state["buffer"] is None and self.method.learns:
            print(f"[{self.label}] checkpoint has no replay buffer: resuming with an empty one "
                  "(not identical to an uninterrupted run)", file=sys.stderr)
        for key, value in state["counters"].items():
            setattr(self, key, value)
        self.seconds = dict(state["seconds"])
        self.base_seconds_offset = state["base_seconds"]
        self._wall_before = state["wall"]
        if self.agent is not None:
            self.agent.load_state_dict(state["agent"])
            for name, opt_state in state["optimizers"].items():
                getattr(self.agent, name).load_state_dict(opt_state)
        self.method.load_state_dict(state["method"])
        self.generator.set_state(state["rng"]["engine"])
        self.method.generator.set_state(state["rng"]["method"])
        torch.set_rng_state(state["rng"]["torch"])
        self.env.load_state_dict(state["env"])
        if state["buffer"] is not None:
            self.buffer.load_state_dict(state["buffer"])
        self.eval_rows, self.train_rows = state["eval_rows"], state["train_rows"]
        window = state["log_window"]
        self._since_log = dict(window)
        # The checkpoint was taken right after every env began a new episode: begin them again.
        self.obs = self.env.reset_envs(list(range(self.env.num_envs)), self.env.current_seeds)
        if state["obs"] is not None and not torch.allclose(self.obs, state["obs"], atol=1e-5):
            print(f"[{self.label}] warning: restarted envs do not reproduce the checkpoint's observations; "
                  "the resumed run may differ from an uninterrupted one", file=sys.stderr)
        return True


def atomic_write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


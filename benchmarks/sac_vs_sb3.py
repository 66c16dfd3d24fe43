"""Correctness of the SAC core alone: our engine's plain ``sac`` vs stable-baselines3's SAC on
Pendulum-v1 (dense reward), same hyperparameters (SB3 zoo's Pendulum settings), same seeds.

    python benchmarks/sac_vs_sb3.py --steps 20000 --seeds 0 1 2 --impl ours sb3 --out /tmp/sac_vs_sb3

Writes one JSON per (impl, seed) with the evaluation curve (10 deterministic episodes every
2000 steps) and prints the final mean returns. Known result: SAC reaches about -150 to -200.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import torch

HP = dict(gamma=0.99, tau=0.005, batch_size=256, lr=1e-3, learning_starts=1000, hidden=(256, 256))
EVAL_EVERY, EVAL_EPISODES = 2000, 10


class DenseEpisodeEnv(gym.Wrapper):
    """Pendulum with the project's per-episode info contract, keeping its dense reward."""

    def __init__(self, env):
        super().__init__(env)
        self._ret, self._t = 0.0, 0

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._ret, self._t = 0.0, 0
        return np.asarray(obs, np.float32), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._ret += float(reward)
        self._t += 1
        info = dict(info, success=False)
        if terminated or truncated:
            info["episode"] = dict(success_once=False, success_at_end=False, episode_return=self._ret,
                                   length=self._t, truncated=bool(truncated))
        return np.asarray(obs, np.float32), float(reward), terminated, truncated, info


def make_pendulum():
    return DenseEpisodeEnv(gym.wrappers.RescaleAction(gym.make("Pendulum-v1"), -1.0, 1.0))


def run_ours(seed: int, steps: int, out: Path) -> dict:
    from bench.rundir import RunFiles
    from methods.engine import Engine, EngineConfig
    from methods.method import MethodContext, get_method
    from methods.sac import SACConfig
    from tasks.envs import VecTaskEnv

    spec = SimpleNamespace(id="gym/Pendulum-v1", obs_dim=3, act_dim=1, horizon=200)
    torch.manual_seed(seed)
    cls = get_method("sac")
    method = cls(cls.Config(), MethodContext(spec=spec, num_envs=1, eval_envs=1, make_base=None, base_arch=None,
                                             chunk=1, seed=seed, generator=torch.Generator().manual_seed(seed + 2)))
    engine_cfg = EngineConfig(total_steps=steps, num_envs=1, eval_every=EVAL_EVERY, eval_episodes=EVAL_EPISODES,
                              eval_envs=1, checkpoint_every=10 * steps, log_every=1000, reward_shift=0.0)
    sac = SACConfig(gamma=HP["gamma"], tau=HP["tau"], batch_size=HP["batch_size"], actor_lr=HP["lr"],
                    critic_lr=HP["lr"], training_freq=1, utd=1.0, learning_starts=HP["learning_starts"],
                    hidden=HP["hidden"], max_grad_norm=1e9)
    engine = Engine(engine_cfg, sac, method, VecTaskEnv(spec, [make_pendulum()], seed),
                    VecTaskEnv(spec, [make_pendulum()], seed + 1), RunFiles(out / f"ours_seed{seed}"), seed,
                    progress=False)
    summary = engine.run()
    engine.close()
    curve = [(r["env_step"], r["return"]) for r in engine.eval_rows]
    return {"curve": curve, "final_return": curve[-1][1], "seconds": summary["wall_time"]}


def run_sb3(seed: int, steps: int, out: Path) -> dict:
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.evaluation import evaluate_policy

    eval_env = gym.wrappers.RescaleAction(gym.make("Pendulum-v1"), -1.0, 1.0)
    curve = []

    class Evaluate(BaseCallback):
        def _on_step(self):
            if self.num_timesteps % EVAL_EVERY == 0:
                mean, _ = evaluate_policy(self.model, eval_env, n_eval_episodes=EVAL_EPISODES, deterministic=True)
                curve.append((self.num_timesteps, float(mean)))
            return True

    model = SAC("MlpPolicy", gym.wrappers.RescaleAction(gym.make("Pendulum-v1"), -1.0, 1.0), seed=seed,
                learning_rate=HP["lr"], gamma=HP["gamma"], tau=HP["tau"], batch_size=HP["batch_size"],
                learning_starts=HP["learning_starts"], train_freq=1, gradient_steps=1,
                policy_kwargs=dict(net_arch=list(HP["hidden"])), device="cpu")
    mean, _ = evaluate_policy(model, eval_env, n_eval_episodes=EVAL_EPISODES, deterministic=True)
    curve.append((0, float(mean)))
    start = time.perf_counter()
    model.learn(steps, callback=Evaluate())
    return {"curve": curve, "final_return": curve[-1][1], "seconds": round(time.perf_counter() - start, 1)}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--impl", nargs="+", default=["ours", "sb3"], choices=["ours", "sb3"])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, default=Path("/tmp/sac_vs_sb3"))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    for impl in args.impl:
        for seed in args.seeds:
            result = (run_ours if impl == "ours" else run_sb3)(seed, args.steps, args.out)
            (args.out / f"{impl}_seed{seed}.json").write_text(json.dumps(result))
            print(f"{impl} seed {seed}: final return {result['final_return']:.1f} ({result['seconds']} s); "
                  f"curve {[round(r) for _, r in result['curve']]}", flush=True)


if __name__ == "__main__":
    main()

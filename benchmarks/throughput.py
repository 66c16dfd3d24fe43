"""Training-loop throughput, side by side in one process (same machine, same threads):

1. our Policy Decorator loop (4 envs, 3x256 nets, batch 1024, UTD 0.25, training every 64);
2. stable-baselines3 SAC with the same networks, batch, UTD and 4 envs (no base policy);
3. the machine's limit: env stepping + base inference, each timed alone, plus the mandated
   updates at the machine's matmul rate: every matrix product of one update (forward and backward,
   FLOPs counted) replayed alone at its own shapes and thread count (``benchmarks/hardware.py``),
   nothing else. Our own update, timed alone, is printed beside it.

    python benchmarks/throughput.py --task adroit/Door --base bet --steps 4000 --threads 2
    python benchmarks/throughput.py --task maniskill/StackCube --base bet --no-sb3
    python benchmarks/throughput.py --task adroit/Pen --method rlpd --demos pen_expert_25.npz --no-sb3

``--method`` measures another method's loop (``--set`` adds its overrides); the physical limit is
Policy Decorator's alone, so other methods print only their own rate.

Env-steps/s are measured after learning starts (updates running), not counting evaluation.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from hardware import cpu_isa, record_gemms, time_gemms
from update_profile import build

NETS = dict(hidden="[256,256,256]", batch=1024, training_freq=64, utd=0.25)


def ours(task: str, base: str, warm: int, steps: int, threads: int, base_ckpt: str | None, demos: str | None,
         method: str = "policy_decorator", extra: tuple[str, ...] = ()) -> dict:
    from bench.training import train_online

    out = Path(tempfile.mkdtemp()) / "run"
    sets = [f"sac.hidden={NETS['hidden']}", f"sac.batch_size={NETS['batch']}", f"sac.training_freq={NETS['training_freq']}",
            f"sac.utd={NETS['utd']}", f"sac.learning_starts={warm}", "engine.num_envs=4", f"engine.threads={threads}",
            f"engine.eval_every={warm + steps}", "engine.eval_episodes=1", "engine.eval_envs=1",
            f"engine.checkpoint_every={10 * (warm + steps)}", f"engine.log_every={warm}", *extra]
    summary = train_online(task, method, base, steps=warm + steps, overrides=sets, out=out,
                           base_checkpoint=base_ckpt, demos=demos, progress=False)
    rows = [r.split(",") for r in (out / "train.csv").read_text().splitlines()[1:]]
    at = {}
    for step, _, key, value in rows:
        at.setdefault(int(step), {})[key] = float(value)
    first, last = at[min(at)], at[max(at)]
    span = max(at) - min(at)
    collect = last["collect_seconds"] - first["collect_seconds"]
    update = last["update_seconds"] - first["update_seconds"]
    base_s = last["base_seconds"] - first["base_seconds"]
    return {"env_steps_per_s": span / (collect + update), "seconds_per_env_step": {
        "collect_excl_base": (collect - base_s) / span, "base": base_s / span, "update": update / span},
        "updates": last["updates"] - first["updates"], "summary": summary}


def sb3(task: str, warm: int, steps: int, threads: int) -> dict:
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import DummyVecEnv

    from tasks.registry import get_task, suite_module

    spec = get_task(task)
    torch.set_num_threads(threads)
    # the raw env (SB3's Monitor adds its own episode info), same horizon
    venv = DummyVecEnv([lambda: suite_module(spec.suite).make_env(spec) for _ in range(4)])
    marks = {}

    class Clock(BaseCallback):
        def _on_step(self):
            if self.num_timesteps >= warm and "start" not in marks:
                marks["start"] = (time.perf_counter(), self.num_timesteps)
            return True

    model = SAC("MlpPolicy", venv, batch_size=NETS["batch"], learning_starts=warm, learning_rate=1e-4,
                train_freq=(NETS["training_freq"] // 4, "step"), gradient_steps=round(NETS["training_freq"] * NETS["utd"]),
                gamma=0.97, tau=0.01, policy_kwargs=dict(net_arch=[256, 256, 256]), device="cpu", seed=0)
    model.learn(warm + steps, callback=Clock())
    t0, n0 = marks["start"]
    return {"env_steps_per_s": (model.num_timesteps - n0) / (time.perf_counter() - t0)}


def limit(task: str, base: str, threads: int, base_ckpt: str | None, demos: str | None) -> dict:
    """Each piece alone: env step (4 envs), one base call per decision, 0.25 updates per env step."""
    from bench.training import load_base
    from tasks.envs import make_vec_env
    from tasks.registry import get_task

    torch.set_num_threads(threads)
    spec = get_task(task)
    if base_ckpt is None:
        from bench.bases import obtain_base

        base_ckpt = obtain_base(task, base, demos_path=demos, progress=False)[0].checkpoint
    make_base, chunk, _ = load_base(spec, base, base_ckpt)
    env = make_vec_env(spec, 4, 0)
    env.reset()
    start, n = time.perf_counter(), 300
    for _ in range(n):
        env.step(np.random.uniform(-1, 1, (4, spec.act_dim)))
    env_s = (time.perf_counter() - start) / (4 * n)
    policy = make_base(4, 0)
    obs = env.reset()
    for _ in range(5):
        policy.act(obs)
    start = time.perf_counter()
    for _ in range(50):
        policy.act(obs)
    base_s = (time.perf_counter() - start) / (4 * 50)
    env.close()

    agent, method, buffer, g = build(task, NETS["batch"], method_name="policy_decorator", make_base=make_base,
                                     base_arch=base, chunk=chunk)
    cfg = agent.cfg
    for _ in range(3):
        agent.update(buffer.sample(cfg.batch_size, g), method, g)
    start, n = time.perf_counter(), 20
    for _ in range(n):
        out = agent.update(buffer.sample(cfg.batch_size, g), method, g)
    float(out["critic_loss"])
    update_s = (time.perf_counter() - start) / n
    gemms = time_gemms(record_gemms(lambda: agent.update(buffer.sample(cfg.batch_size, g), method, g)))
    per_step = env_s + base_s + NETS["utd"] * gemms["gemm_seconds"]
    return {"env_step_s": env_s, "base_per_env_step_s": base_s, "update_s": update_s,
            "update_gemm_s": gemms["gemm_seconds"], "update_gflop": gemms["gemm_flops"] / 1e9,
            "gemms_per_update": gemms["gemms"], "gemm_gflops_per_s": gemms["gflops_per_s"],
            "ours_alone_env_steps_per_s": 1 / (env_s + base_s + NETS["utd"] * update_s),
            "env_steps_per_s": 1 / per_step}


def table(result: dict) -> str:
    """The comparison as a Markdown table, the machine in its caption."""
    lim, ours_sps = result["limit"], result["ours"]["env_steps_per_s"]
    ms = result["ours"]["seconds_per_env_step"]
    rows = [("our loop", ours_sps, f"{ms['collect_excl_base'] * 1e3:.1f} / {ms['base'] * 1e3:.1f} / "
             f"{ms['update'] * 1e3:.1f} ms per env step (env+actor / base / updates)"),
            ("our parts, each timed alone", lim["ours_alone_env_steps_per_s"],
             f"one update {lim['update_s'] * 1e3:.1f} ms"),
            ("the machine's limit", lim["env_steps_per_s"],
             f"env {lim['env_step_s'] * 1e3:.1f} + base {lim['base_per_env_step_s'] * 1e3:.1f} ms per step; an update's "
             f"{lim['gemms_per_update']} matmuls ({lim['update_gflop']:.2f} GFLOP) alone {lim['update_gemm_s'] * 1e3:.1f} ms "
             f"at {lim['gemm_gflops_per_s']:.0f} GFLOP/s")]
    if "sb3" in result:
        rows.insert(1, ("stable-baselines3 SAC (same nets, batch, UTD, envs; no base)", result["sb3"]["env_steps_per_s"], ""))
    isa = result["machine"]
    lines = [f"{result['task']}, {result['base']} base, batch {result['batch']}, UTD {result['utd']}, {result['threads']} "
             f"threads; CPU: {isa['cpu']} ({', '.join(isa['isa']) or 'no AVX2'}; torch {isa['torch_capability']})", "",
             "| | env-steps/s | notes |", "|---|---|---|"]
    lines += [f"| {name} | {sps:.1f} | {note} |" for name, sps, note in rows]
    lines += ["", f"ours / limit: {ours_sps / lim['env_steps_per_s']:.0%} of the limit"
              + (f"; ours / SB3: {ours_sps / result['sb3']['env_steps_per_s']:.2f}x" if "sb3" in result else "")]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--task", default="adroit/Door")
    parser.add_argument("--base", default="bet")
    parser.add_argument("--base-ckpt", default=None)
    parser.add_argument("--demos", default=None)
    parser.add_argument("--warm", type=int, default=2000, help="env steps before learning starts")
    parser.add_argument("--steps", type=int, default=4000, help="env steps measured with updates")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--no-sb3", action="store_true")
    parser.add_argument("--only-sb3", action="store_true")
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--method", default="policy_decorator")
    parser.add_argument("--set", action="append", default=[], help="extra overrides for --method")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    machine = cpu_isa()
    result = {"task": args.task, "base": args.base, "threads": args.threads, "method": args.method,
              "cpu": machine["cpu"], "machine": machine, **NETS}
    print("cpu:", result["cpu"], result["machine"]["isa"], flush=True)
    if args.method != "policy_decorator":
        result["ours"] = ours(args.task, args.base, args.warm, args.steps, args.threads, args.base_ckpt, args.demos,
                              args.method, tuple(args.set))
        ours_info = result["ours"]
        print(f"{args.method}: {ours_info['env_steps_per_s']:.1f} env-steps/s after learning starts, "
              f"{json.dumps(ours_info['seconds_per_env_step'])} s per env step", flush=True)
        return
    if not args.only_sb3:
        result["limit"] = limit(args.task, args.base, args.threads, args.base_ckpt, args.demos)
        print("limit:", json.dumps(result["limit"]), flush=True)
        result["ours"] = ours(args.task, args.base, args.warm, args.steps, args.threads, args.base_ckpt, args.demos)
        print("ours:", json.dumps({k: v for k, v in result["ours"].items() if k != "summary"}), flush=True)
    if not args.no_sb3:
        result["sb3"] = sb3(args.task, args.warm, args.steps, args.threads)
        print("sb3:", json.dumps(result["sb3"]), flush=True)
    if args.only_sb3:
        return
    print(table(result))
    if args.out:
        args.out.write_text(json.dumps(result, indent=2, default=str))


if __name__ == "__main__":
    main()

"""What image observations cost: the same Policy Decorator run on state and on rgb observations
(the networks on the base's frozen embedding, and with their own DrQ encoder on image replay:
``rl_encoder=drq``), one after the other on one machine, and where an rgb env step's time goes
(simulation, rendering, the frozen encoder).

    python benchmarks/image_cost.py --task adroit/Pen --state-base S.pt --rgb-base R.pt --steps 2000

Both runs use the same engine settings (4 envs, updates as in the quick profile, no evaluation
after step 0) and one torch thread; the figure is each run's own env-steps/s over its steps.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np
import torch
from hardware import cpu_isa

from bench.training import load_base, train_online
from tasks.envs import make_env
from tasks.registry import get_task


def _run(task, base_ckpt, obs_mode, steps, arch, extra=()) -> float:
    overrides = ["engine.threads=1", f"engine.eval_every={steps}", "engine.eval_episodes=4",
                 "sac.learning_starts=500", f"engine.checkpoint_every={steps}", f"obs_mode={obs_mode}", *extra]
    with tempfile.TemporaryDirectory() as out:
        summary = train_online(task, "policy_decorator", base=arch, steps=steps, overrides=overrides, out=out,
                               base_checkpoint=base_ckpt, progress=False)
    return summary["env_steps_per_s"]


def _split(task, rgb_base, arch, steps=200) -> dict:
    """Seconds per env step of the simulator alone, of simulator + rendering, and of the encoder per frame."""
    spec = get_task(task)
    rng = np.random.default_rng(0)
    out = {}
    for mode in ("state", "rgb"):
        env = make_env(spec, obs_mode=mode)
        env.reset(seed=0)
        start = time.perf_counter()
        for _ in range(steps):
            _, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, spec.act_dim).astype(np.float32))
            if terminated or truncated:
                env.reset()
        out[mode] = (time.perf_counter() - start) / steps
        env.close()
    make_base, _, _ = load_base(spec, arch, rgb_base, obs_mode="rgb")
    frames = np.zeros((4, *make_env(spec, obs_mode="rgb").observation_space["rgb"].shape), np.uint8)
    states = np.zeros((4, spec.obs_dim), np.float32)
    make_base.encoder(states, frames)
    start = time.perf_counter()
    for _ in range(50):
        make_base.encoder(states, frames)
    out["encoder"] = (time.perf_counter() - start) / 50 / 4
    return out


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--task", default="adroit/Pen")
    parser.add_argument("--arch", default="diffusion")
    parser.add_argument("--state-base", required=True)
    parser.add_argument("--rgb-base", required=True)
    parser.add_argument("--steps", type=int, default=2000)
    args = parser.parse_args()
    torch.set_num_threads(1)
    machine = cpu_isa()
    print(f"{args.task}, Policy Decorator, {args.steps} env steps, 4 envs, 1 torch thread; CPU: {machine['cpu']} "
          f"({', '.join(machine['isa'])})")
    split = _split(args.task, args.rgb_base, args.arch)
    print(f"per env step: simulator {split['state'] * 1e3:.2f} ms, simulator + render {split['rgb'] * 1e3:.2f} ms; "
          f"encoder {split['encoder'] * 1e3:.2f} ms per frame (batch of 4)")
    state = _run(args.task, args.state_base, "state", args.steps, args.arch)
    rgb = _run(args.task, args.rgb_base, "rgb", args.steps, args.arch)
    drq = _run(args.task, args.rgb_base, "rgb", args.steps, args.arch, ["rl_encoder=drq"])
    print(f"state: {state:.1f} env-steps/s; rgb, frozen embedding: {rgb:.1f} env-steps/s ({state / rgb:.2f}x slower); "
          f"rgb, DrQ encoder: {drq:.1f} env-steps/s ({state / drq:.2f}x slower)")


if __name__ == "__main__":
    main()

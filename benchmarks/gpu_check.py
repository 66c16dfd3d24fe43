"""The GPU check, one command on a machine with CUDA:

    python benchmarks/gpu_check.py [--door-ckpt CKPT] [--stackcube-ckpt CKPT]

1. Parity: a tiny Policy Decorator run on Adroit Door (MLP base, 1.5k env steps, batch 256),
   once with ``engine.device=cpu`` and once with ``engine.device=cuda``; the step-0 evaluation
   (the base alone, acting on the CPU) must be identical and the first logged losses within
   ``TOLERANCE`` of each other (the updates' noise comes from the device's generator, so the
   runs are the same algorithm on different random draws, not the same numbers).
2. Speed: a short Policy Decorator run on ManiSkill StackCube (BeT base) with the learner on the
   GPU and 16 envs (simulated on the CPU: ``engine.env_workers`` of them in worker processes;
   ManiSkill's own GPU simulation is not wired into bench yet), its env-steps/s and the GPU's peak
   memory beside the same run on the CPU.

It prints the device, the GPU and the CPU, and exits non-zero if a check fails. Without CUDA it
says so and exits 2.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import torch
from hardware import cpu_isa

TOLERANCE = 0.25  # relative, on each first-row loss mean (hundreds of updates each)


def _run(task: str, base: str, device: str, steps: int, extra: list[str], base_ckpt: str | None) -> tuple[dict, Path]:
    from bench.training import train_online

    out = Path(tempfile.mkdtemp()) / f"{task.replace('/', '_')}_{device}"
    summary = train_online(task, "policy_decorator", base, steps=steps, out=out, base_checkpoint=base_ckpt,
                           overrides=[f"engine.device={device}", *extra], progress=False)
    return summary, out


def _first_losses(run: Path) -> dict[str, float]:
    from bench.rundir import TRAIN, read_csv_rows

    rows = read_csv_rows(run / TRAIN, ("env_step", "key", "value"))
    first = min(int(r["env_step"]) for r in rows)
    return {r["key"]: float(r["value"]) for r in rows if int(r["env_step"]) == first and r["key"].endswith("_loss")}


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--door-ckpt", default=None, help="an MLP Door base (default: trained now, quick profile)")
    parser.add_argument("--stackcube-ckpt", default=None, help="a BeT StackCube base (default: trained now)")
    parser.add_argument("--stackcube-steps", type=int, default=8000)
    parser.add_argument("--workers", type=int, default=4)
    args = parser.parse_args()
    machine = cpu_isa()
    print(f"CPU: {machine['cpu']} ({', '.join(machine['isa'])}); torch {torch.__version__}", flush=True)
    if not torch.cuda.is_available():
        print("no CUDA device: torch sees none, so there is nothing to check here", flush=True)
        return 2
    print(f"GPU: {torch.cuda.get_device_name()} ({torch.cuda.get_device_properties(0).total_memory / 2**30:.0f} GiB)",
          flush=True)
    failures = []

    tiny = ["sac.batch_size=256", "sac.learning_starts=500", "engine.num_envs=4", "engine.eval_every=1500",
            "engine.eval_episodes=4", "engine.log_every=1000"]
    door = {}
    for device in ("cpu", "cuda"):
        door[device] = _run("adroit/Door", "mlp", device, 1500, tiny, args.door_ckpt)
        print(f"Door {device}: {door[device][0]['env_steps_per_s']} env-steps/s, recorded device "
              f"{door[device][0].get('device')}", flush=True)
    (cpu, cpu_dir), (gpu, gpu_dir) = door["cpu"], door["cuda"]
    if cpu["base_success"] != gpu["base_success"]:
        failures.append(f"step-0 evaluations differ: {cpu['base_success']} vs {gpu['base_success']}")
    cpu_losses, gpu_losses = _first_losses(cpu_dir), _first_losses(gpu_dir)
    for key, value in cpu_losses.items():
        close = abs(gpu_losses[key] - value) <= TOLERANCE * max(abs(value), 1e-3)
        print(f"  first {key}: cpu {value:.4g}, cuda {gpu_losses[key]:.4g} {'ok' if close else 'FAIL'}", flush=True)
        if not close:
            failures.append(f"{key} {value:.4g} vs {gpu_losses[key]:.4g}")

    speed = ["engine.num_envs=16", f"engine.env_workers={args.workers}", "engine.eval_every=100000",
             "engine.eval_episodes=4", "sac.learning_starts=2000"]
    for device in ("cpu", "cuda"):
        torch.cuda.reset_peak_memory_stats()
        summary, _ = _run("maniskill/StackCube", "bet", device, args.stackcube_steps, speed, args.stackcube_ckpt)
        memory = torch.cuda.max_memory_allocated() / 2**20
        print(f"StackCube {device}: {summary['env_steps_per_s']} env-steps/s (evaluation excluded), "
              f"{summary['wall_time']} s wall, GPU peak {memory:.0f} MiB", flush=True)
    print(json.dumps({"failures": failures}), flush=True)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())

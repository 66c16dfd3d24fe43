"""Where one SAC update's time goes, and what each speed lever buys, in one process.

The update of the throughput benchmark (twin 3x256 critics and a 3x256 actor on Door's shapes,
batch 1024): the torch profiler's top ops, the share of matrix products (``benchmarks/hardware.py``
times them alone), then the update under each lever, interleaved so that load drifts hit all alike:
``fused_adam`` (one fused Adam kernel per optimiser), ``bf16`` (autocast of the update),
``compile`` (``torch.compile`` of the update) and ``threads``.

    python benchmarks/update_profile.py --threads 2
"""

from __future__ import annotations

import argparse
import contextlib
import json
import time

import torch
from hardware import cpu_isa, record_gemms, time_gemms


def build(task: str, batch: int, fused: bool = False, method_name: str = "sac", make_base=None,
          base_arch: str | None = None, chunk: int = 1):
    """A method's SAC agent on ``task``'s shapes and a buffer of random rows to update it from."""
    from methods.method import MethodContext, get_method
    from methods.replay import ReplayBuffer
    from methods.sac import SACAgent, SACConfig
    from tasks.registry import get_task

    spec = get_task(task)
    cls = get_method(method_name)
    method = cls(cls.Config(), MethodContext(spec, 4, 1, make_base, base_arch, chunk, 0, torch.Generator()))
    cfg = SACConfig(batch_size=batch, fused_adam=fused)
    torch.manual_seed(0)
    agent = SACAgent(cfg, method.actor_in_dim, method.actor_out_dim, spec.obs_dim, method.critic_action_dim)
    method.agent = agent
    fields = {"obs": spec.obs_dim, "next_obs": spec.obs_dim, "actor_out": method.actor_out_dim, "reward": 0,
              "terminated": 0, **method.extra_fields()}
    buffer = ReplayBuffer(8192, fields)
    g = torch.Generator().manual_seed(0)
    buffer.add({k: torch.randn(8192, w, generator=g) if w else -torch.ones(8192) for k, w in fields.items()})
    return agent, method, buffer, g


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--task", default="adroit/Door")
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--updates", type=int, default=20, help="timed updates per lever and repeat")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--levers", default="default,fused_adam,bf16,compile")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(json.dumps(cpu_isa()), flush=True)

    agent, method, buffer, g = build(args.task, args.batch)
    step = lambda: agent.update(buffer.sample(args.batch, g), method, g)  # noqa: E731
    for _ in range(3):
        step()
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        for _ in range(5):
            step()
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15), flush=True)
    gemms = time_gemms(record_gemms(step))
    print(f"matmuls alone: {gemms['gemms']} products, {gemms['gemm_flops'] / 1e9:.2f} GFLOP, "
          f"{gemms['gemm_seconds'] * 1e3:.1f} ms at {gemms['gflops_per_s']:.0f} GFLOP/s", flush=True)

    variants = {}
    for lever in args.levers.split(","):
        a, m, b, gen = build(args.task, args.batch, fused=lever == "fused_adam")
        context = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if lever == "bf16" else contextlib.nullcontext
        update = torch.compile(a.update) if lever == "compile" else a.update

        def run(a=a, m=m, b=b, gen=gen, context=context, update=update):
            with context():
                return update(b.sample(args.batch, gen), m, gen)
        start = time.perf_counter()
        for _ in range(3):
            run()
        print(f"{lever}: warm-up {time.perf_counter() - start:.1f} s", flush=True)
        variants[lever] = (run, [])
    for _ in range(args.repeats):
        for lever, (run, times) in variants.items():
            start = time.perf_counter()
            for _ in range(args.updates):
                out = run()
            float(out["critic_loss"])
            times.append((time.perf_counter() - start) / args.updates)
    base = min(variants["default"][1]) if "default" in variants else None
    for lever, (_, times) in variants.items():
        best = min(times)
        print(f"{lever:>10}: {best * 1e3:6.1f} ms per update (best of {args.repeats})"
              + (f", {base / best:.2f}x default" if base else ""), flush=True)


if __name__ == "__main__":
    main()

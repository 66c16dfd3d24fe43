"""Seconds per gradient step of a base policy's offline training, by batch size and thread count.

The paper's BeT recipe (``tab:bet_train``) is 5,000 steps x batch 2,048 on Adroit; this says
what one step costs here, so a budget in samples can be turned into hours before it starts.
It runs the training step ``methods.base.train.fit`` runs (sample windows, loss, backward,
clip, AdamW) on a task's real demonstrations, nothing else.

    python benchmarks/base_train_cost.py --demos ../shared/data/adroit/door_human_25.npz \
        --arch bet --batch 2048 --threads 1,2 --steps 10
"""

from __future__ import annotations

import argparse
import time

import torch

from benchmarks.hardware import cpu_isa
from methods.base.frozen import Normalizer
from methods.base.models import get_arch
from methods.base.train import WindowSampler, default_config, training_stats
from tasks.demos import obtain
from tasks.registry import get_task


def seconds_per_step(task: str, demos: str, arch: str, batch: int, threads: int, steps: int,
                     profile: str = "paper") -> float:
    torch.set_num_threads(threads)
    spec = get_task(task)
    dataset = obtain(spec, from_path=demos).dataset
    config = default_config(arch, spec.suite, profile)
    model_cls, _ = get_arch(arch)
    model = model_cls(spec.obs_dim, spec.act_dim, config.model)
    sampler = WindowSampler(dataset, model.window, Normalizer(training_stats(dataset, config.optim)))
    generator = torch.Generator().manual_seed(0)
    model.prepare(sampler.actions, generator)
    opt = torch.optim.AdamW(model.parameters(), lr=config.optim.lr, weight_decay=config.optim.weight_decay)
    model.train()

    def step() -> None:
        obs, actions = sampler.batch(torch.randint(len(sampler), (batch,), generator=generator))
        loss = model.loss(obs, actions)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), config.optim.grad_clip)
        opt.step()

    step()  # warm-up: allocator and thread pool
    start = time.perf_counter()
    for _ in range(steps):
        step()
    return (time.perf_counter() - start) / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="adroit/Door")
    parser.add_argument("--demos", required=True)
    parser.add_argument("--arch", default="bet")
    parser.add_argument("--batch", default="2048", help="comma-separated batch sizes")
    parser.add_argument("--threads", default="1,2", help="comma-separated thread counts")
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--total-steps", type=int, default=5000, help="steps of the budget to project")
    args = parser.parse_args()
    info = cpu_isa()
    print(f"CPU: {info['cpu']} ({', '.join(info['isa']) or 'no AVX2'}), torch {torch.__version__}")
    for batch in (int(b) for b in args.batch.split(",")):
        for threads in (int(t) for t in args.threads.split(",")):
            s = seconds_per_step(args.task, args.demos, args.arch, batch, threads, args.steps)
            print(f"{args.arch} {args.task} batch {batch:5d}, {threads} thread(s): {s:6.3f} s/step, "
                  f"{args.total_steps} steps = {s * args.total_steps / 3600:5.2f} h "
                  f"({args.total_steps * batch / 1e6:.1f}M samples)", flush=True)


if __name__ == "__main__":
    main()

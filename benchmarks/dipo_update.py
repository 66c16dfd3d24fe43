"""Seconds per DIPO update at batch 256 on the Pen Diffusion Policy base, the target actor
sampled through the merged copy (``MergedCopy``, the default) or through its adapters, the two
interleaved in one process so that load on the machine hits both alike.

    python benchmarks/dipo_update.py CKPT [--reps 4] [--threads 1]
"""

from __future__ import annotations

import argparse
import copy
import time

import torch

from methods.base.frozen import load_model
from methods.dipo import ActionMemory, DIPOAgent
from methods.finetune import add_adapters
from methods.sac import SACConfig


class _Method:  # what DIPOAgent.update reads off the dipo method
    def __init__(self, model, obs_dim, rows):
        self.executed, self.act_dim = model.executed, model.act_dim
        self.memory = ActionMemory({"obs": obs_dim, "window": 2 * obs_dim, "sequence": model.config.pred_horizon
                                    * model.act_dim})
        self.memory.add(rows)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("ckpt")
    parser.add_argument("--reps", type=int, default=4)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    model, _, _ = load_model(args.ckpt)
    obs_dim, act_dim, chunk = model.obs_dim, model.act_dim, model.config.act_horizon
    sac = SACConfig(batch_size=256, critic_layer_norm=True, actor_lr=3e-4, critic_lr=3e-4)
    g = torch.Generator().manual_seed(0)
    n = 2048
    rows = {"obs": torch.randn(n, obs_dim, generator=g), "window": torch.randn(n, 2 * obs_dim, generator=g),
            "sequence": torch.rand(n, model.config.pred_horizon * act_dim, generator=g) * 2 - 1}
    batch = {"obs": rows["obs"][:256], "next_obs": rows["obs"][256:512], "window_next": rows["window"][:256],
             "actor_out": torch.rand(256, chunk * act_dim, generator=g) * 2 - 1, "reward": -torch.ones(256),
             "terminated": torch.zeros(256)}
    agents = {}
    for kind in ("merged", "adapters"):
        actor = copy.deepcopy(model)
        add_adapters(actor, 8, 16)
        agent = DIPOAgent(actor, copy.deepcopy(model), sac, obs_dim, chunk * act_dim, 20, 0.03, 0.1, 2.0)
        if kind == "adapters":
            agent._target_sampler.refresh = lambda target=agent.actor_target: target
        agents[kind] = (agent, _Method(model, obs_dim, rows))
    seconds = {kind: [] for kind in agents}
    for _ in range(args.reps + 1):  # the first round warms up
        for kind, (agent, method) in agents.items():
            start = time.perf_counter()
            agent.update(batch, method, g)
            seconds[kind].append(time.perf_counter() - start)
    from bench.training import cpu_model

    cpu = cpu_model()
    for kind, values in seconds.items():
        print(f"{kind}: {sum(values[1:]) / args.reps:.2f} s per update (batch 256, {args.threads} thread(s), {cpu})")


if __name__ == "__main__":
    main()

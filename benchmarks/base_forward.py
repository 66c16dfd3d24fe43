"""Time one batched forward pass (one action or chunk) of each base architecture.

    python benchmarks/base_forward.py --envs 16 --obs-dim 39 --act-dim 28 --threads 2
"""

import argparse
import time

import torch

from methods.base.models import ARCHITECTURES, get_arch


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--envs", type=int, default=16)
    parser.add_argument("--obs-dim", type=int, default=39)
    parser.add_argument("--act-dim", type=int, default=28)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=30)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    for name in sorted(ARCHITECTURES):
        cls, config_cls = get_arch(name)
        model = cls(args.obs_dim, args.act_dim, config_cls()).eval()
        obs = torch.randn(args.envs, model.obs_horizon, args.obs_dim)
        with torch.no_grad():
            for _ in range(3):
                model.predict(obs)
            start = time.perf_counter()
            for _ in range(args.repeats):
                model.predict(obs)
        ms = (time.perf_counter() - start) / args.repeats * 1000
        params = sum(p.numel() for p in model.parameters())
        print(f"{name:10s} {params / 1e6:5.2f}M params  {ms:7.2f} ms per forward "
              f"({model.act_horizon} action(s), {ms / model.act_horizon:6.2f} ms per env step)")


if __name__ == "__main__":
    main()

"""What the machine can do for one update: its matrix products, counted and timed alone.

``record_gemms(fn)`` runs ``fn`` once and records every matrix product torch dispatches in it
(forward and backward: mm, addmm, bmm, baddbmm) with its operands' shapes and strides;
``time_gemms`` replays each distinct product alone on fresh random operands of the same layout,
at the current thread count, and sums count x time. That sum is the update's floor on this
machine: the same products, nothing else (no elementwise ops, optimiser, Python), at the BLAS's
own rate for exactly these shapes. ``cpu_isa`` says which vector units the CPU has.

    python benchmarks/hardware.py            # a 1024x256x256 product's rate, the CPU and its ISA
"""

from __future__ import annotations

import time
from collections import Counter
from pathlib import Path

import torch
from torch.utils._python_dispatch import TorchDispatchMode

GEMMS = {torch.ops.aten.mm.default, torch.ops.aten.addmm.default, torch.ops.aten.bmm.default,
         torch.ops.aten.baddbmm.default}


def cpu_isa() -> dict:
    """CPU model, the vector extensions that matter for fp32/bf16 matmuls, torch's dispatch level."""
    from bench.training import cpu_model

    flags: set[str] = set()
    try:
        flags = next((set(line.split(":", 1)[1].split()) for line in Path("/proc/cpuinfo").read_text().splitlines()
                      if line.startswith("flags")), set())
    except OSError:
        pass
    isa = [name for name, flag in (("AVX2", "avx2"), ("AVX-512", "avx512f"), ("AVX512-BF16", "avx512_bf16"),
                                   ("AMX", "amx_bf16")) if flag in flags]
    return {"cpu": cpu_model(), "isa": isa, "torch_capability": torch.backends.cpu.get_cpu_capability(),
            "threads": torch.get_num_threads()}


def _operand_layouts(func, args) -> tuple:
    """(shape, stride) of the product's operands; addmm/baddbmm's bias is the first."""
    tensors = [a for a in args if isinstance(a, torch.Tensor)]
    return tuple((tuple(t.shape), tuple(t.stride()), t.dtype) for t in tensors)


def _flops(func, layouts) -> int:
    if func in (torch.ops.aten.mm.default, torch.ops.aten.addmm.default):
        (m, k), (_, n) = layouts[-2][0], layouts[-1][0]
        return 2 * m * k * n
    (b, m, k), (_, _, n) = layouts[-2][0], layouts[-1][0]
    return 2 * b * m * k * n


class _Recorder(TorchDispatchMode):
    def __init__(self):
        super().__init__()
        self.calls: Counter = Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func in GEMMS:
            self.calls[(func, _operand_layouts(func, args))] += 1
        return func(*args, **(kwargs or {}))


def record_gemms(fn) -> Counter:
    """{(op, operand layouts): count} of the matrix products in one call of ``fn``."""
    recorder = _Recorder()
    with recorder:
        fn()
    return recorder.calls


def _operand(shape, stride, dtype) -> torch.Tensor:
    operand = torch.empty_strided(shape, stride, dtype=dtype)
    operand.copy_(torch.randn(shape).to(dtype))
    return operand


def time_gemms(calls: Counter, min_seconds: float = 0.05) -> dict:
    """Each distinct product timed alone (median of repeats); the count-weighted sum and FLOPs."""
    total_s, total_flops, rows = 0.0, 0, []
    for (func, layouts), count in calls.items():
        operands = [_operand(*layout) for layout in layouts]
        for _ in range(3):
            func(*operands)
        times = []
        deadline = time.perf_counter() + min_seconds
        while len(times) < 5 or time.perf_counter() < deadline:
            start = time.perf_counter()
            func(*operands)
            times.append(time.perf_counter() - start)
        seconds = sorted(times)[len(times) // 2]
        flops = _flops(func, layouts)
        total_s += count * seconds
        total_flops += count * flops
        rows.append({"op": func.__name__, "shapes": [layout[0] for layout in layouts], "count": count,
                     "ms": seconds * 1e3, "gflops_per_s": flops / seconds / 1e9})
    return {"gemm_seconds": total_s, "gemm_flops": total_flops, "gemms": sum(calls.values()),
            "gflops_per_s": total_flops / max(total_s, 1e-12) / 1e9, "products": rows}


def main() -> None:
    a, b = torch.randn(1024, 256), torch.randn(256, 256)
    calls = record_gemms(lambda: a @ b)
    timed = time_gemms(calls, min_seconds=0.5)
    print(cpu_isa())
    print(f"1024x256 @ 256x256 fp32: {timed['gflops_per_s']:.0f} GFLOP/s")


if __name__ == "__main__":
    main()
